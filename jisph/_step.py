"""The ISPH step of Farmani et al. (2019), section 4, built by a factory from named pure stages.

    0. neighbours   update the jax-md list (rebuild only past half the skin)
    1. density      ρ⁰_i = Σ m W(r_i − r_j)                       (12)   [only with viscosity]
    2. predict      u* = u + (g + (μ/ρ)∇²u) Δt,  r* = r + u* Δt     (13)-(15)
                    [+ the wall friction ρ C_f |u_t| u_t, where traced  (D11)]
    3. density*     prune pairs to 2h at r*; ρ*_i = Σ m W(r*_i − r*_j) (16)
    4. surface      free-surface weight from ρ* < β (ρ0)_i, the surface band   (11)
    5. ppe          assemble (8) (+ the exterior of cut supports) with the scheme's
                    source and dummy offsets, solve by CG            (17)-(19)
    6. correct      u_{n+1} = u* − (1/ρ*)∇P Δt                     (18), (20)
                    r_{n+1} = r_n + (u_{n+1} + u_n) Δt / 2          (21)
    7. shift        Fickian shifting (the scheme's), then the guards
    8. outflow      fluid past the open end leaves the active set
    9. time step    the scheme's rule (10) or adaptive; a step past the list's reach is
                    rejected and retried with half the Δt (adaptive)

The stages' choices come from `SceneConfig.scheme` (`_schemes`, `_stages`; decisions.md D1).

`SceneConfig` holds the static choices (decided at trace time: a scene without viscosity never
traces the viscous stage, one without an open end never traces the outflow stage). `Params`
(calibratable physics) is an argument of the step, so a new β or μ never recompiles. Walls and
dummies never move, so the terms only fluid needs (viscosity, the pressure gradient, the wall
guard, shifting) run on the fluid rows of the pair tables alone (`NeighborSpec.fluid_rows`),
and the pairs between two solids are found once (`_neighbors.SolidPairs`): each step prunes
only the fluid rows and the solid rows' fluid neighbours.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _kernels as K
from . import _neighbors as nb
from . import _operators as ops
from ._pressure import (PPESystem, ProjectionSystem, row_laplacian, aggregates, coarse_layout,
                        make_cg_solve)
from . import _stages as stages
from ._results import RECOVERABLE, Code
from ._schemes import DEFAULT_SCHEME, SCHEMES, Scheme, get_scheme, stage_names
from ._state import Kind, ParticleState, Params

# "auto" uses the two-level preconditioner from this many particles (Brookshaw operator only),
# with at most `SceneConfig.coarse_size` = 64 aggregates. Measured in the cases' own flows
# (decisions.md D14, benchmarks/investigations/coarse_size.py), ms per step against Jacobi:
# 1.1-1.2x faster at 2.0k (Martin & Moyce a/dr = 20), 1.0-1.1x at 3.0k (the hump, h0/10),
# 1.1-1.4x at 4.6k-9.7k; at 15k (the sill's thin layers) 0.8-1.0x. The former 3000 was
# measured with 512 aggregates, whose coarse level cost more than it saved below that.
AUTO_TWO_LEVEL_MIN = 2000
PRECONDITIONERS = ("auto", "jacobi", "two_level")


def uses_two_level(config, n_particles: int) -> bool:
    """Whether the PPE of a scene of `n_particles` gets the two-level preconditioner."""
    if config.preconditioner == "auto":
        return config.laplacian == "brookshaw" and n_particles >= AUTO_TWO_LEVEL_MIN
    return config.preconditioner == "two_level"


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static (trace-time) choices of a scene: its numerical `scheme` and its scene data.

    The scheme's stages are read through the config (``config.source`` is
    ``config.scheme.source``); build a config with scheme overrides by `scene_config`.

    Attributes:
      dr: initial particle spacing (m).
      scheme: the `Scheme` (default: "flood"; `_schemes.SCHEMES`).
      dtype: "float64" or "float32".
      viscosity: trace the viscous term (9); False skips stage 1 and the viscous part of 2.
      wall_friction: trace the quadratic wall friction of Params.friction_coefficient in the
        predictor (`_stages.wall_shear`, decisions.md D11); False (default) skips it.
      open_end_x: x beyond which fluid leaves the domain (free outfall), or None (closed).
      park: ``(x0, y0, spacing, columns)`` of the parking lattice where fluid that left is put
        (slot i at (x0 + (i mod columns)·spacing, y0 − (i div columns)·spacing)), one slot per
        particle and farther apart than the list cutoff; required with `open_end_x`.
      lost_particles: a fluid particle that leaves the search box is "remove"d (parked,
        counted in StepInfo.lost, warned about) or makes the run "stop" (LEFT_DOMAIN). None
        (default): "remove" where the scene has a parking lattice (every channel case,
        decisions.md D12), else "stop".
      blow_up_speed: a fluid speed above this multiple of Params.u_ref stops the run (BLOW_UP).
      cg_rtol: relative residual at which CG stops; 0 (default) chooses by dtype: 1e-6 in
        float64 (decisions.md D9: at 1e-5 SPHERIC Test 5 blows up at 0.41 s), 1e-4 in float32
        (its rounding floor is a true residual of about 1e-5).
      cg_maxiter: iteration limit of CG (hitting it is reported as CG_NOT_CONVERGED).
      max_step_displacement: largest displacement per step, in dr, that the neighbour list
        covers. With the adaptive time step a step past it is rejected and retried with half
        the Δt (StepInfo.rejected); with eq. (10) it stops the run (STEP_TOO_LARGE).
      skin: jax-md dr_threshold in dr (0.9: decisions.md D15).
      dt_max: upper bound of Δt (s), or None.
      gate: ``(rows, lift)``: the solid particles `rows` (the wall and dummy lines of a gate,
        `_geometry.add_body`) move upwards at `Params.gate_speed` from t = 0 until they have
        risen `lift` (m), at t = lift / gate_speed (the speed is a parameter, the rows and the
        lift are scene data: decisions.md D10). Their velocity enters the viscous term, the
        PPE source and the wall guard as that of a moving wall; their pairs with the other
        solids are left out. None: no gate.
      bed_polyline: ``(xs, ys, x_lo, x_hi)``: the bed surface as a polyline that is a function
        of x, and the end-wall faces (x_hi None for an open end), for the scheme's bed guard.
        None: the scene has no such bed and the guard does not run.
      preconditioner: of the PPE's CG. "jacobi", "two_level" (Brookshaw only: Jacobi plus an
        additive coarse correction over square aggregates, `_pressure.preconditioner`) or
        "auto" (two_level with the Brookshaw operator from `AUTO_TWO_LEVEL_MIN` particles).
      coarse_size: the largest number of aggregates of "two_level" (default 64: per step 1.4-2.1x
        faster than 512 in moving flows of 2k-10k particles, though CG takes 1.6-2.2x the
        iterations; decisions.md D14).
      static_solid_pairs: find the pairs between two solid particles once (walls and dummies
        never move; `_neighbors.SolidPairs`). Needs particles ordered fluid first and the
        Brookshaw operator; otherwise ignored. Same operator, same trajectory to rounding.
    """

    dr: float
    scheme: Scheme = dataclasses.field(default_factory=get_scheme)
    dtype: str = "float64"
    viscosity: bool = True
    wall_friction: bool = False
    open_end_x: Optional[float] = None
    park: Optional[tuple] = None
    lost_particles: Optional[str] = None
    blow_up_speed: float = 20.0
    cg_rtol: float = 0.0
    cg_maxiter: int = 1000
    max_step_displacement: float = 0.25
    skin: float = 0.9
    dt_max: Optional[float] = None
    bed_polyline: Optional[tuple] = None
    gate: Optional[tuple] = None
    preconditioner: str = "auto"
    coarse_size: int = 64
    static_solid_pairs: bool = True

    def __getattr__(self, name):
        # the scheme's stages read through the config (only called for names not found)
        if name != "scheme" and name in stage_names():
            return getattr(self.scheme, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __post_init__(self):
        def need(name, value, allowed):
            if value not in allowed:
                raise ValueError(f"SceneConfig.{name} = {value!r}; allowed: {', '.join(allowed)}")

        if isinstance(self.scheme, str):
            object.__setattr__(self, "scheme", get_scheme(self.scheme))
        if not isinstance(self.scheme, Scheme):
            raise ValueError(f"SceneConfig.scheme = {self.scheme!r}; allowed: a Scheme or one "
                             f"of {', '.join(SCHEMES)}")
        need("preconditioner", self.preconditioner, PRECONDITIONERS)
        if self.preconditioner == "two_level" and self.laplacian != "brookshaw":
            raise ValueError("SceneConfig.preconditioner = 'two_level' needs laplacian = "
                             "'brookshaw' (its coarse operator is built from the pair weights "
                             "of eq. 8)")
        if int(self.coarse_size) < 2:
            raise ValueError(f"SceneConfig.coarse_size must be >= 2, got {self.coarse_size!r}")
        if self.lost_particles is not None:
            need("lost_particles", self.lost_particles, ("remove", "stop"))
            if self.lost_particles == "remove" and self.park is None:
                raise ValueError("SceneConfig.lost_particles = 'remove' needs a parking "
                                 "lattice (SceneConfig.park)")
        need("dtype", self.dtype, ("float64", "float32"))
        if float(self.cg_rtol) == 0.0:
            object.__setattr__(self, "cg_rtol", 1e-6 if self.dtype == "float64" else 1e-4)
        for name in ("dr", "cg_rtol", "max_step_displacement", "skin"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"SceneConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.open_end_x is not None and self.park is None:
            raise ValueError("SceneConfig.park is required when open_end_x is set")
        if self.gate is not None:
            if len(self.gate) != 2:
                raise ValueError(f"SceneConfig.gate = (rows, lift) (the speed is "
                                 f"Params.gate_speed); got a tuple of {len(self.gate)}")
            rows, lift = self.gate
            if len(rows) == 0 or not float(lift) > 0:
                raise ValueError(f"SceneConfig.gate = (rows, lift) needs rows and lift > 0 (m); "
                                 f"got {len(rows)} rows, lift = {lift!r}")
        if int(self.cg_maxiter) < 1:
            raise ValueError(f"SceneConfig.cg_maxiter must be >= 1, got {self.cg_maxiter!r}")

    @property
    def uses_static_solid_pairs(self) -> bool:
        """`static_solid_pairs` where it applies: the Brookshaw operator (the projection
        operator keeps one table over all rows)."""
        return self.static_solid_pairs and self.laplacian == "brookshaw"

    def moving_mask(self, n: int):
        """``[n]`` bool of the gate's particles (host), or None without a gate."""
        if self.gate is None:
            return None
        mask = np.zeros(n, bool)
        mask[np.asarray(self.gate[0], int)] = True
        return mask

    @property
    def jdtype(self):
        return jnp.float64 if self.dtype == "float64" else jnp.float32


def scene_config(dr: float, scheme=DEFAULT_SCHEME, **kwargs) -> SceneConfig:
    """A `SceneConfig` whose keyword arguments may also name scheme stages, which override
    the stages of `scheme` (a name or a `Scheme`): ``scene_config(0.01, shifting=False)``."""
    stages = {k: kwargs.pop(k) for k in list(kwargs) if k in stage_names()}
    fields = {f.name for f in dataclasses.fields(SceneConfig)}
    unknown = sorted(set(kwargs) - fields)
    if unknown:
        raise ValueError(f"unknown SceneConfig key(s) {', '.join(unknown)}; allowed: "
                         f"{', '.join(sorted(fields - {'dr', 'scheme'}))} and the scheme's "
                         f"stages {', '.join(stage_names())}")
    return SceneConfig(dr=dr, scheme=get_scheme(scheme, **stages), **kwargs)



@dataclasses.dataclass(frozen=True)
class StepInfo:
    """Per-step diagnostics returned by the scan (each field ``[n_steps]`` after a chunk)."""

    dt: jax.Array
    cg_iterations: jax.Array
    cg_residual: jax.Array
    v_max: jax.Array
    n_surface: jax.Array
    lost: jax.Array  # fluid particles removed this step because they left the box
    guarded: jax.Array  # fluid particles put back above the bed / inside the end walls
    rebuilt: jax.Array  # True where the jax-md list was rebuilt in this step (stage 0)
    taken: jax.Array  # False for no-op steps (past the target time) and rejected steps
    rejected: jax.Array  # True where the step was rejected and Δt halved (adaptive rule)


jax.tree_util.register_dataclass(
    StepInfo, data_fields=["dt", "cg_iterations", "cg_residual", "v_max", "n_surface", "lost",
                           "guarded", "rebuilt", "taken", "rejected"], meta_fields=[])


surface_weight = stages.surface_weight  # re-exported: the calibration's level reads it


def make_step(config: SceneConfig, spec: nb.NeighborSpec, pair_capacity: int, solve=None,
              solids: Optional[nb.SolidPairs] = None):
    """Return ``step(carry, params, t_target) -> (carry, StepInfo)``.

    ``carry = (state, nbrs, code)``; `code` is the running `Code` bit mask. `solve` is the
    injected pressure solver ``solve(system, b, x0) -> (x, SolveInfo)`` (default: PCG).
    `solids` (`_neighbors.solid_pairs` of the scene): the static solid-solid pairs; with them
    (and the Brookshaw operator) the per-step tables skip those pairs. Without: one table over
    all rows. Both give the same step.
    """
    if solve is None:
        solve = make_cg_solve(config.cg_rtol, config.cg_maxiter)
    dr = config.dr
    step_limit = config.max_step_displacement * dr
    split = solids is not None and config.uses_static_solid_pairs
    gate = None
    if config.gate is not None:
        gate = np.asarray(config.gate[0], np.int32)
        gate_lift = float(config.gate[1])

    def full(a_rows, n):
        """Pad fluid-row results with zeros for the solid rows (which never move)."""
        pad = n - a_rows.shape[0]
        if pad == 0:
            return a_rows
        return jnp.concatenate([a_rows, jnp.zeros((pad,) + a_rows.shape[1:], a_rows.dtype)])

    def step(carry, params: Params, t_target):
        state, nbrs, code = carry
        code_in = code
        # towards an output time, split the last two steps' worth evenly: no step shorter than
        # half the CFL step (the pressure of a projection carries the divergence left by the
        # previous step over Δt, so a sliver of a step would report an inflated pressure)
        rem = t_target - state.time
        dt = jnp.where(rem <= state.dt, rem, jnp.where(rem < 2 * state.dt, 0.5 * rem, state.dt))
        h = params.h_over_dr * dr
        m = params.rho0 * dr * dr
        eta = params.eta_over_h * h
        gvec = jnp.stack([jnp.zeros_like(params.g), -params.g])
        fluid = (state.kind == Kind.FLUID) & state.active  # inactive fluid never moves again
        solid = state.kind != Kind.FLUID
        x, u = state.position, state.velocity
        n = x.shape[0]
        nf = n if spec.fluid_rows is None else int(spec.fluid_rows)

        with jax.named_scope("neighbours"):
            reference = nbrs.reference_position
            nbrs = nb.update(spec, nbrs, x)
            rebuilt = jnp.any(nbrs.reference_position != reference)
            code = code | nb.error_bits(nbrs)

        with jax.named_scope("predict"):
            acc = jnp.broadcast_to(gvec, u.shape)
            if config.viscosity or config.wall_friction:
                p0 = ops.pairs(nbrs.idx[:nf], x, h)  # fluid rows only
            if config.wall_friction:
                acc = acc + full(stages.wall_shear(
                    p0, state.kind, state.normal, u, state.active, params.friction_coefficient,
                    dr, 0.5 * stages.wetted_wall_sum(h, dr)), n)
            if config.viscosity:
                rho_n = full(ops.summation_density(p0, m, h), n)  # (12)
                rho_n = jnp.where(solid, state.rho_ref, rho_n)
                acc = acc + full(ops.viscous_acceleration(p0, m, u, rho_n, params.mu, eta),
                                 n)  # (13)
            u_star = jnp.where(fluid[:, None], u + acc * dt, 0.0)  # (14)
            x_star = jnp.where(fluid[:, None], x + u_star * dt, x)  # (15)
            if gate is not None:  # the gate over this step: its mean velocity, its new place
                gate_speed = params.gate_speed
                gate_stop = gate_lift / gate_speed
                lift = gate_speed * jnp.clip(gate_stop - state.time, 0.0, dt)
                v_gate = jnp.stack([jnp.zeros_like(lift), lift / dt])
                u_star = u_star.at[gate].set(v_gate)
                x_star = x_star.at[gate].add(v_gate * dt)
            moved = jnp.max(jnp.where(fluid, jnp.sum((x_star - x) ** 2, axis=1), 0.0))
            if gate is not None:  # the list covers the gate's motion too
                moved = jnp.maximum(moved, lift * lift)

        with jax.named_scope("density_star"):
            if split:  # fluid rows: all neighbours; solid rows: fluid ones; solid pairs: static
                idx, over = nb.prune(nbrs.idx[:nf], x_star, state.active, K.SUPPORT * h,
                                     pair_capacity)
                tables = [ops.pairs(idx, x_star, h)]
                for r0, nr, cap in solids.blocks:
                    sidx, over_s = nb.prune(nbrs.idx[r0:r0 + nr], x_star, state.active,
                                            K.SUPPORT * h, cap, start=r0,
                                            neighbour=state.kind == Kind.FLUID)
                    over = over | over_s
                    tables.append(ops.pairs(sidx, x_star, h, start=r0))
                w_ss = jax.ops.segment_sum(K.w(K.safe_norm(solids.r2), h), solids.i - nf,
                                           num_segments=n - nf)
                rho_star = jnp.concatenate([ops.summation_density(t, m, h) for t in tables])
                rho_star = rho_star.at[nf:].add(m * w_ss)  # (16)
            else:
                idx, over = nb.prune(nbrs.idx, x_star, state.active, K.SUPPORT * h,
                                     pair_capacity)
                if gate is not None:  # no pairs between the gate and the other solids
                    mv = np.append(config.moving_mask(n), False)  # padding index n: False
                    sol = jnp.append(solid, False)
                    cross = solid[:, None] & sol[idx] & (mv[:n, None] != jnp.asarray(mv)[idx])
                    idx = jnp.where(cross, n, idx)
                tables = (ops.pairs(idx, x_star, h),)
                rho_star = ops.summation_density(tables[0], m, h)  # (16)
            code = code | jnp.where(over, int(Code.PAIR_OVERFLOW), 0)

        with jax.named_scope("surface"):
            unknown = (state.kind != Kind.DUMMY) & state.active
            rho_lat = K.lattice_density(params.h_over_dr, params.rho0)
            divr = None
            cut_rule = config.free_surface in ("kernel", "exterior")
            if cut_rule and (config.source == "relaxed" or config.shifting):
                divr = jnp.concatenate([ops.position_divergence(
                    t, m, jnp.where(solid, state.rho_ref, rho_star)) for t in tables])
            s = stages.surface_weight(rho_star, rho_lat, params, config.free_surface)
            # a wall particle with no fluid neighbour has an empty PPE row: always P = 0
            wet = jnp.concatenate([jnp.any(ops.gather(fluid, t.idx), axis=1)
                                   for t in tables]).astype(s.dtype)
            s = jnp.where(solid, wet if config.wall_unknowns == "wetted" else wet * s, s)
            s = jnp.where(unknown, s, 0.0)  # (11)
            band = None
            if (config.source == "relaxed" or config.shifting
                    or config.clamp_negative_pressure == "surface_band"):
                # where the support is cut: 1 − s, and with the cut-support rules (which do
                # not detect a surface row) the ∇·r test too
                surf = 1.0 - s
                if cut_rule:
                    surf = jnp.maximum(surf, 1.0 - stages.divr_weight(divr))
                band = jnp.where(fluid, stages.surface_band(tables, jnp.where(
                    fluid, surf, 0.0)), 0.0)

        with jax.named_scope("ppe"):
            rho_op = jnp.where(solid, state.rho_ref, rho_star)
            offset = None
            if config.dummy_pressure == "hydrostatic":
                offset = stages.dummy_offset(state, x_star, gvec, params.rho0, s)
            system, b, x0, scale = assemble_ppe(config, tables, state, u_star, rho_star, rho_op,
                                                s, fluid, params, dt, m, eta, x_star,
                                                solids if split else None, band, offset)
            q, info = solve(system, b, x0)
            pressure = system.expand(s * q) * scale  # dummies copy their wall particle
            if offset is not None:
                pressure = pressure + offset  # ... plus the hydrostatic offset
            if config.clamp_negative_pressure == "surface_band":  # decisions.md D22
                pressure = pressure + band * jnp.maximum(-pressure, 0.0)
            elif config.clamp_negative_pressure:
                pressure = jnp.maximum(pressure, 0.0)
            code = code | jnp.where(info.converged, 0, int(Code.CG_NOT_CONVERGED))

        with jax.named_scope("correct"):
            pf = tables[0].head(nf)  # the fluid rows
            grad_p = full(ops.pressure_gradient(pf, m, pressure, rho_op), n)  # (6)
            u_new = jnp.where(fluid[:, None], u_star - grad_p * dt, 0.0)  # (18), (20)
            if config.wall_guard:
                u_new = full(_wall_guard(pf, u_new, state.kind, state.normal, fluid,
                                         0.5 * dr,
                                         wall_velocity=None if gate is None else u_star), n)
            x_new = jnp.where(fluid[:, None], x + 0.5 * (u_new + u) * dt, x)  # (21)
            if gate is not None:  # moved as predicted; the velocity of the next step
                moving = (state.time + dt < gate_stop).astype(x.dtype)
                u_new = u_new.at[gate].set(jnp.stack([jnp.zeros_like(moving),
                                                      gate_speed * moving]))
                x_new = x_new.at[gate].set(x_star[gate])

        if config.shifting:
            with jax.named_scope("shift"):
                d_x, d_u = stages.shift(pf, m, rho_op, u_new, band, params, h, dr, dt)
                x_new = jnp.where(fluid[:, None], x_new + full(d_x, n), x_new)
                u_new = jnp.where(fluid[:, None], u_new + full(d_u, n), u_new)

        guarded = jnp.zeros((), jnp.int32)
        if config.bed_guard and config.bed_polyline is not None:
            with jax.named_scope("bed_guard"):
                x_new, u_new, guarded = _bed_guard(config.bed_polyline, x_new, u_new, fluid,
                                                   dr)

        active = state.active
        lo = jnp.asarray(spec.origin, x_new.dtype)
        hi = lo + jnp.asarray(spec.box, x_new.dtype)
        outside = fluid & jnp.any((x_new < lo) | (x_new >= hi), axis=1)
        lost_rule = config.lost_particles or ("remove" if config.park is not None else "stop")
        lost = outside & active if lost_rule == "remove" else jnp.zeros_like(outside)
        if config.park is not None:
            with jax.named_scope("outflow"):
                left = lost
                if config.open_end_x is not None:
                    left = left | (fluid & active & (x_new[:, 0] > config.open_end_x))
                active = active & ~left
                x0, y0, spacing, columns = config.park
                i = jnp.arange(x.shape[0])
                col, row = (i % columns).astype(x.dtype), (i // columns).astype(x.dtype)
                slot = jnp.stack([x0 + col * spacing, y0 - row * spacing], 1)
                u_new = jnp.where(left[:, None], 0.0, u_new)
                x_new = jnp.where(left[:, None], slot.astype(x_new.dtype), x_new)

        with jax.named_scope("time_step"):
            live = fluid & active
            speed2 = jnp.where(live, jnp.sum(u_new * u_new, axis=1), 0.0)
            v_max = jnp.sqrt(jnp.max(speed2))
            du = u_new - u
            a_max = jnp.sqrt(jnp.max(jnp.where(live, jnp.sum(du * du, axis=1), 0.0))) / dt
            v_cfl = v_max if gate is None else jnp.maximum(v_max, gate_speed * moving)
            dt_next = stages.next_time_step(config.time_step, params, dr, h, v_cfl, a_max,
                                            config.viscosity, config.dt_max)
            # the whole step's displacement (correction, shift, guard), not only the predictor
            moved_all = jnp.max(jnp.where(live, jnp.sum((x_new - x) ** 2, axis=1), 0.0))
            too_far = (moved_all > step_limit**2) | (moved > step_limit**2)

        with jax.named_scope("checks"):
            finite = (jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(u_new))
                      & jnp.all(jnp.isfinite(pressure)))
            code = code | jnp.where(finite, 0, int(Code.NONFINITE))
            code = code | jnp.where(v_max > config.blow_up_speed * params.u_ref,
                                    int(Code.BLOW_UP), 0)
            if lost_rule == "stop":
                code = code | jnp.where(jnp.any(outside), int(Code.LEFT_DOMAIN), 0)
            code = code | jnp.where(jnp.any(lost), int(Code.LOST_PARTICLES), 0)
            reject = jnp.asarray(False)
            if config.time_step == "adaptive":
                # rejected: the state stays, Δt halves, and the step is taken again (a select,
                # not a branch: the same cost under vmap, differentiable). Its own findings
                # are void except table overflows (the chunk reruns those); a Δt already
                # below 1e-3 of the floor's CFL step stops the run instead.
                floor = 1e-3 * dr / params.u_ref
                reject = too_far & finite & (dt > floor)
                code = jnp.where(reject, code_in | (code & int(RECOVERABLE)), code)
                code = code | jnp.where(too_far & ~reject, int(Code.STEP_TOO_LARGE), 0)
            else:
                code = code | jnp.where(too_far, int(Code.STEP_TOO_LARGE), 0)

        new = state.replace(
            position=x_new, velocity=u_new, pressure=pressure, density=rho_star,
            active=active, time=state.time + dt, dt=dt_next.astype(state.dt.dtype),
            step=state.step + 1,
        )
        if config.time_step == "adaptive":
            halved = state.replace(dt=(0.5 * dt).astype(state.dt.dtype))
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(reject, a, b), halved, new)
        info_out = StepInfo(jnp.where(reject, 0.0, dt), info.iterations, info.residual, v_max,
                            jnp.sum((s < 0.5) & fluid).astype(jnp.int32),
                            jnp.where(reject, 0, jnp.sum(lost)).astype(jnp.int32),
                            jnp.where(reject, 0, guarded), rebuilt, ~reject, reject)
        return (new, nbrs, code), info_out

    return step




def _bed_guard(guard, x, u, fluid, dr):
    """Put fluid below the bed surface back onto it (vertically, the bed being a function of
    x) and beyond an end-wall face back to it; remove the velocity into the wall there."""
    xs, ys, x_lo, x_hi = guard
    px = jnp.asarray(xs, x.dtype)
    py = jnp.asarray(ys, x.dtype)
    yb = jnp.interp(x[:, 0], px, py)
    k = jnp.clip(jnp.searchsorted(px, x[:, 0]) - 1, 0, px.shape[0] - 2)
    slope = (py[k + 1] - py[k]) / (px[k + 1] - px[k])
    n = jnp.stack([-slope, jnp.ones_like(slope)], 1) / jnp.sqrt(1.0 + slope**2)[:, None]
    below = fluid & (x[:, 1] < yb)
    vn = jnp.sum(u * n, axis=1)
    u = jnp.where((below & (vn < 0))[:, None], u - vn[:, None] * n, u)
    x = x.at[:, 1].set(jnp.where(below, yb + 1e-3 * dr, x[:, 1]))
    left = fluid & (x[:, 0] < x_lo)
    x = x.at[:, 0].set(jnp.where(left, x_lo + 1e-3 * dr, x[:, 0]))
    u = u.at[:, 0].set(jnp.where(left, jnp.maximum(u[:, 0], 0.0), u[:, 0]))
    hit = below | left
    if x_hi is not None:
        right = fluid & (x[:, 0] > x_hi)
        x = x.at[:, 0].set(jnp.where(right, x_hi - 1e-3 * dr, x[:, 0]))
        u = u.at[:, 0].set(jnp.where(right, jnp.minimum(u[:, 0], 0.0), u[:, 0]))
        hit = hit | right
    return x, u, jnp.sum(hit).astype(jnp.int32)


def _wall_guard(pr, u, kind, normal, fluid, d_min, passes: int = 2, wall_velocity=None):
    """Remove the velocity with which a fluid particle moves into the wall.

    For a fluid particle nearer than d_min to some wall particles (pairs at the predicted
    positions), the velocity into the solid along those wall particles' outward normals is
    removed: each pass takes the close wall particle whose normal the velocity enters most and
    removes that component. Tangential velocity is kept; identical normals (a flat or sloped
    wall) act once; at a corner the second pass takes the other wall.

    Measured reason for this form: an earlier form removed the approach along each close
    pair's direction, summed over the pairs; a film particle on a slope, held between two wall
    particles, lost its velocity towards both and stopped dead (18 of 168 particles frozen on
    the 22° slope of tests/data/drain.toml, at exactly zero speed). The second pass is for
    corners, where one normal does not hold both walls. (A PySPH dam-break blow-up once
    blamed on a single-normal form was the free-surface flicker at β = 0.94; see Params.beta.)
    `wall_velocity` (``[N, 2]``, e.g. a moving gate's): the velocity into the solid is taken
    relative to the wall particle's; None: every wall is at rest.
    Returns the velocities of the table's rows, ``[R, 2]``.
    """
    r = pr.rows  # the table may cover only the first (fluid) rows
    u, fluid = u[:r], fluid[:r]
    wall_j = ops.gather(kind, pr.idx) == Kind.WALL
    close = wall_j & (pr.r2 < d_min * d_min) & (pr.mask > 0) & fluid[:, None]
    n = ops.gather(normal, pr.idx)  # [R, K, 2]
    wall_un = (0.0 if wall_velocity is None
               else jnp.sum(ops.gather(wall_velocity, pr.idx) * n, axis=-1))
    for _ in range(passes):
        un = jnp.where(close, jnp.sum(u[:, None, :] * n, axis=-1) - wall_un, 0.0)  # into > 0
        k = jnp.argmax(un, axis=1)
        worst = jnp.take_along_axis(un, k[:, None], axis=1)[:, 0]
        nk = jnp.take_along_axis(n, k[:, None, None], axis=1)[:, 0]
        u = u - jnp.maximum(worst, 0.0)[:, None] * nk
    return u

def coarse_aggregates(config, state, position):
    """The two-level preconditioner's aggregates of the unknowns (fluid and wall particles
    that are active) at `position`: ``(agg[N], n_agg, n_used)``."""
    side, n_agg = coarse_layout(state.kind.shape[0], config.coarse_size, config.dr)
    unknown = (state.kind != Kind.DUMMY) & state.active
    agg, used = aggregates(lax.stop_gradient(position), unknown, side, n_agg)
    return agg, n_agg, used


def assemble_ppe(config, tables, state, u_star, rho_star, rho_op, s, fluid, params, dt, m, eta,
                 x_star, solids=None, band=None, offset=None):
    """The PPE (17)-(19) at the predicted positions `x_star`: ``(system, b, x0, scale)``.

    `tables`: the 2h pair table of all rows, or (with `solids`) those of the fluid rows and
    of the solid rows with their fluid neighbours. Solve ``system.matvec(q) = b`` (from
    ``x0``); the pressure is ``system.expand(s * q) * scale`` (+ `offset`). `band`: the
    surface band of `_stages.surface_band` (the "relaxed" source). `offset` ``[N]``: the
    hydrostatic dummy pressures c of `_stages.dummy_offset` (Brookshaw only): with P = E q + c
    the system is Eᵀ L E q = Eᵀ (b − L c), still symmetric positive definite (decisions.md D3).
    """
    solid = state.kind != Kind.FLUID
    h = params.h_over_dr * config.dr

    def rows(fn, *args):  # fn on every table, stacked over the rows
        return jnp.concatenate([fn(t, *args) for t in tables])

    div = None
    if config.source != "density_invariant":
        # solid-solid pairs add nothing here: both velocities are zero
        div = rows(ops.divergence, m, u_star, rho_op, config.divergence_form)
        if config.wall_source == "normal":
            div = jnp.where(solid, rows(ops.normal_divergence, m, u_star, rho_op,
                                        state.normal), div)
    rhs = stages.ppe_source(config.source, div, rho_star, state.rho_ref, solid, dt, params, h,
                            band)
    if config.laplacian == "brookshaw":
        a = [ops.laplacian_weights(t, m, rho_op, eta) for t in tables]  # (8)
        system = PPESystem(tables[0].idx, a[0], s, state.mirror)
        if config.free_surface == "exterior":  # the cut part of a fluid row's support: P = 0
            full_sum = K.lattice_laplacian_sum(params.h_over_dr, params.eta_over_h, config.dr,
                                               m, rho_op)
            present = jnp.concatenate([jnp.sum(w, axis=1) for w in a])
            ext = jnp.where(fluid, jnp.maximum(full_sum - present, 0.0), 0.0)
            system = dataclasses.replace(system, ext=ext)
        if solids is not None:
            # the static solid-solid part, folded onto the wall particles: extra columns of
            # the wall line's block (weights from Params each step, pairs found once)
            nw, kc = solids.wall_idx.shape
            h = params.h_over_dr * config.dr
            a_ss = ops.laplacian_weight(
                solids.r2, K.f(K.safe_norm(solids.r2), h),
                state.rho_ref[solids.i] + state.rho_ref[solids.j], m, eta)
            wall_a = jax.ops.segment_sum(a_ss, solids.slot, num_segments=nw * kc + 1)
            idx_s, a_s = [t.idx for t in tables[1:]], a[1:]
            b = solids.wall_block
            idx_s[b] = jnp.concatenate([idx_s[b], solids.wall_idx], axis=1)
            a_s[b] = jnp.concatenate([a_s[b], wall_a[:-1].reshape(nw, kc)], axis=1)
            # the solid blocks (consecutive rows) merged into one table, padded to the widest:
            # CG applies one table fewer per iteration (measured, float64, median of 7-9
            # interleaved rounds: the mat-vec 177 -> 164 us at 4.9k particles, 479 -> 464 us at
            # 17k, for 7-9 % more slots)
            width = max(i.shape[1] for i in idx_s)
            n = rho_op.shape[0]
            idx_m = jnp.concatenate([jnp.pad(i, ((0, 0), (0, width - i.shape[1])),
                                             constant_values=n) for i in idx_s])
            a_m = jnp.concatenate([jnp.pad(w, ((0, 0), (0, width - w.shape[1])))
                                   for w in a_s])
            system = dataclasses.replace(system, solid_idx=(idx_m,), solid_a=(a_m,),
                                         solid_start=(tables[1].start,))
        if uses_two_level(config, s.shape[0]):
            agg, n_agg, _ = coarse_aggregates(config, state, x_star)
            system = dataclasses.replace(system, agg=agg, n_agg=n_agg)
        if offset is not None:  # L c from the unfolded tables and the static solid pairs
            lc = jnp.concatenate([row_laplacian(w, t.idx, offset, t.own(offset))
                                  for w, t in zip(a, tables)])
            if solids is not None:
                lc = lc + jax.ops.segment_sum(a_ss * (offset[solids.i] - offset[solids.j]),
                                              solids.i, num_segments=lc.shape[0])
            rhs = rhs + lc
        system = system.fold()  # decisions.md D13
        return system, -s * system.reduce(rhs), state.pressure, jnp.ones_like(rho_op)
    (pr,) = tables
    gm = m * pr.f[..., None] * pr.rij
    stab = None
    if config.projection_stabilisation > 0:
        stab = (config.projection_stabilisation * params.rho0**3
                * ops.laplacian_weights(pr, m, rho_op, eta))
    system = ProjectionSystem(pr.idx, gm, fluid.astype(gm.dtype), s, state.mirror, stab)
    b = -s * system.reduce(rho_op * rhs)
    return system, b, state.pressure / rho_op**2, rho_op**2  # unknown π = P / ρ²

def initial_state(geometry, params: Params, config: SceneConfig, velocity=None,
                  reference_density: str = "lattice") -> ParticleState:
    """Particle state at t = 0 from a `Geometry`.

    reference_density: "lattice" (default) sets (ρ0)_i to the summation density of a full
    lattice at the initial spacing for every particle; "initial" gives each fluid particle its
    own initial summation density (the paper's "allocated" density, one reading of eq. 11).
    """
    dtype = config.jdtype
    n = len(geometry.position)
    pos = jnp.asarray(geometry.position, dtype)
    kind = jnp.asarray(geometry.kind, jnp.int32)
    rho_lat = K.lattice_density(params.h_over_dr.astype(dtype), params.rho0.astype(dtype))
    rho_ref = jnp.full((n,), rho_lat, dtype)
    if reference_density == "initial":
        h = float(params.h_over_dr) * config.dr
        d = pos[:, None, :] - pos[None, :, :] if n <= 4000 else None
        if d is None:
            raise ValueError("reference_density='initial' is implemented for N <= 4000 only")
        r = K.safe_norm(jnp.sum(d * d, -1))
        rho0_i = float(params.rho0) * config.dr**2 * jnp.sum(K.w(r, h), axis=1)
        rho_ref = jnp.where(kind == Kind.FLUID, rho0_i, rho_ref)
    elif reference_density != "lattice":
        raise ValueError(
            f"reference_density = {reference_density!r}; allowed: lattice, initial")
    vel = jnp.zeros((n, 2), dtype) if velocity is None else jnp.asarray(velocity, dtype)
    speed = float(params.u_ref) if config.gate is None else max(float(params.u_ref),
                                                                float(params.gate_speed))
    dt0 = float(params.cfl) * config.dr / speed  # (10); a gate's speed counts
    return ParticleState(
        position=pos, velocity=vel, pressure=jnp.zeros((n,), dtype),
        density=rho_ref, rho_ref=rho_ref, kind=kind,
        active=jnp.ones((n,), bool), mirror=jnp.asarray(geometry.mirror, jnp.int32),
        normal=jnp.asarray(geometry.normal, dtype),
        time=jnp.asarray(0.0, dtype), dt=jnp.asarray(dt0, dtype),
        step=jnp.asarray(0, jnp.int32),
    )
