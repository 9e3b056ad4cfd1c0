"""The ISPH step of Farmani et al. (2019), section 4, built by a factory from named pure stages.

    0. neighbours   update the jax-md list (rebuild only past half the skin)
    1. density      ρ⁰_i = Σ m W(r_i − r_j)                       (12)   [only with viscosity]
    2. predict      u* = u + (g + (μ/ρ)∇²u) Δt,  r* = r + u* Δt     (13)-(15)
    3. density*     prune pairs to 2h at r*; ρ*_i = Σ m W(r*_i − r*_j) (16)
    4. surface      free-surface weight from ρ* < β (ρ0)_i         (11)
    5. ppe          assemble (8) with source (19) and solve by CG  (17)-(19)
    6. correct      u_{n+1} = u* − (1/ρ*)∇P Δt                     (18), (20)
                    r_{n+1} = r_n + (u_{n+1} + u_n) Δt / 2          (21)
    7. outflow      fluid past the open end leaves the active set
    8. time step    Δt = cfl · dr / max(v_max, u_ref), capped       (10)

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
from ._pressure import (PPESystem, ProjectionSystem, aggregates, coarse_layout,
                        make_cg_solve)
from ._results import Code
from ._state import Kind, ParticleState, Params

SOURCES = ("mixed", "density_invariant", "divergence_free", "compression")
DIVERGENCE_FORMS = ("difference", "paper")
SURFACE_RULES = ("hard", "smooth", "kernel")
LAPLACIANS = ("projection", "brookshaw")
WALL_SOURCES = ("full", "normal")
PRECONDITIONERS = ("auto", "jacobi", "two_level")
# "auto" uses the two-level preconditioner from this many particles (Brookshaw operator only).
# Measured (ms per step, Jacobi against two-level, PySPH's dam-break geometry, first 0.05 s):
# 2.0k 16.4 / 17.6, 4.4k 42.6 / 32.4, 9.3k 115 / 79; Martin & Moyce a/dr = 20 (2.0k), whole
# run: 55 / 72 s. Below it the coarse factorisation and solves cost more than they save.
AUTO_TWO_LEVEL_MIN = 3000


def uses_two_level(config, n_particles: int) -> bool:
    """Whether the PPE of a scene of `n_particles` gets the two-level preconditioner."""
    if config.preconditioner == "auto":
        return config.laplacian == "brookshaw" and n_particles >= AUTO_TWO_LEVEL_MIN
    return config.preconditioner == "two_level"


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static (trace-time) choices of a scene.

    Attributes:
      dr: initial particle spacing (m).
      dtype: "float64" or "float32".
      viscosity: trace the viscous term (9); False skips stage 1 and the viscous part of 2.
      open_end_x: x beyond which fluid leaves the domain (free outfall), or None (closed).
      park: ``(x0, y0, spacing, columns)`` of the parking lattice where fluid that left is put
        (slot i at (x0 + (i mod columns)·spacing, y0 − (i div columns)·spacing)), one slot per
        particle and farther apart than the list cutoff, so parked particles never interact and
        never crowd a cell; required with `open_end_x`.
      source: PPE right-hand side. "density_invariant" is eq. (19) as printed,
        (ρ0 − ρ*)/(ρ0 Δt²); "divergence_free" (default) is ∇·u*/Δt (Cummins & Rudman 1999);
        "mixed" is ∇·u*/Δt + α (ρ0 − ρ*)/(ρ0 Δt²) with α = Params.source_relaxation (Asai et
        al. 2012). Measured in a still tank (dr = 0.02): the printed source puts the rows under
        the free surface into tension (their summation density is 0.997 ρ0, above β ρ0) and
        blows up within 0.5 s; "mixed" with the projection operator excites its near-null
        (particle-scale) modes and blows up in one step; "divergence_free" stays bounded.
        "compression" is "mixed" with the density term on compressed particles only,
        ∇·u*/Δt + α min(ρ0 − ρ*, 0)/(ρ0 Δt²) (the clamp of the density error to compression
        that IISPH and position-based fluids use): it pushes apart particles that collapse
        onto each other and never pulls the under-dense rows at a free surface into tension.
        Measured on Martin & Moyce at β = 0.96: with "divergence_free" the a/dr = 20 run of
        the case file blows up at t = 0.38 s (four particles of the thin film behind the front
        on one spot, ρ* = 1.22 ρ0, P = −0.54 MPa, one at 12.8 m/s) and a/dr = 40 at
        0.379 s; with "compression" (α = 0.05) both run through. Not the library default:
        the Martin & Moyce, sill and CADAM case files choose it (README Known limits).
      laplacian: the PPE operator. "brookshaw" (default) is eq. (8) as printed; "projection"
        is D(G P) with the gradient (6) and its adjoint divergence, an exact discrete
        projection (see `_pressure.ProjectionSystem`). Measured: the projection leaves a still
        tank 100× quieter at first (0.3 % of g·dt against 48 % in the surface row) and gives a
        better bed pressure, but costs 7× per mat-vec and 2× the CG iterations, and its wall
        rows hold back thin fronts; (8) is the default for flood waves.
      divergence_form: "difference" (default; exact for uniform flow) or "paper" (eq. 7);
        used for the source with the "brookshaw" operator (the projection operator implies the
        difference form).
      free_surface: "smooth" (default; a C¹ ramp of width Params.surface_width = ε around the
        threshold of eq. 11, exactly 1 in the bulk, differentiable in β) or "hard" (eq. 11 as
        printed, the limit ε → 0). Measured: with the hard rule a particle flipping across
        β ρ0 under the still part of the hump reservoir throws a few particles out at 11 m/s
        (dr = 0.02, t = 0.13 s); with ε = 0.01 the same run is clean and CG needs 25 % fewer
        iterations.
        "kernel" (projection operator only; the still tank's default): no detection; every
        active fluid particle carries a pressure unknown, and P = 0 beyond the free surface
        is carried by the truncated kernel support of the gradient (6) and of its adjoint
        divergence: the missing neighbours of a surface particle act as a pressure-free
        exterior, and D∘G has no constant null vector because (6) of a uniform pressure is
        not zero where the support is cut. β plays no part. Measured (benchmarks/
        still_water_modes, 0.3 x 0.2 m tank, dr = 0.02): with the rule (11) every operator
        has unstable lattice modes (projection 19.6 /s, Brookshaw 6.8 /s, growing without
        oscillation); with "kernel" and projection_stabilisation ε = 1e-4, 1e-3, 1e-2 the
        leading rates are 0.002, 0.008, 0.04 /s (neutral), but 11.6 /s with ε = 0. The
        1 m x 0.5 m tank (ε = 1e-3) stays at v_max = 1.1e-4 √(gH) for 3 s with the bed
        pressure 0.8 % above ρgH. Its thin fronts lag: Martin & Moyce (a/dr = 10) front
        error 12.1 % against 4.1 % with Brookshaw and "smooth".
      wall_unknowns: which wall particles carry a pressure unknown. "wetted" (default): every
        wall particle with a fluid neighbour inside 2h; "density": rule (11) as for fluid
        (ρ* ≥ β ρ0) and a fluid neighbour. Measured: with "density" the dry bed ahead of a
        surge is P = 0 and lets the thin tip through the wall (hump, dr = 0.025, t = 0.1 s;
        Martin & Moyce, a/dr = 20, T = 3.7); "wetted" holds it. With the projection operator
        "wetted" wall rows brake a thin tip to a halt (Martin & Moyce, a/dr = 20, T > 4.6).
      shifting: Fickian particle shifting (Lind et al. 2012) after the correction, tangential
        only on free-surface particles, coefficient Params.shift_coefficient. Off by default:
        in the still tank it did not stop the growth of particle-scale swirls at the
        free-surface/wall corners (A = 0.01 and 0.1 measured).
      wall_guard: after the correction, a fluid particle closer than dr/2 to wall particles
        loses its velocity into the solid along their wall normals, keeping the tangential
        part (`_wall_guard`; not in the paper; a safeguard for fast impacts: without it a
        plunging jet at the lee toe of the hump went through the three wall layers at
        t = 4.3 s, dr = 0.02).
      lost_particles: a fluid particle that leaves the search box (a wall leak or a splash over
        it) is "remove"d (parked, counted per step in StepInfo.lost, warned about) or makes the
        run "stop" (LEFT_DOMAIN). None (default): "remove" where the scene has a parking
        lattice (open ends), else "stop".
      blow_up_speed: a fluid speed above this multiple of Params.u_ref (≈ sqrt(g H)) stops
        the run (BLOW_UP) instead of letting the time step collapse towards zero.
      clamp_negative_pressure: set P < 0 to 0 after the solve (a common ISPH stabiliser).
      cg_rtol: relative residual at which CG stops; 0 (default) chooses by dtype: 1e-6 in
        float64, 1e-4 in float32 (whose rounding floor, measured on the collapse of Martin &
        Moyce, is a true residual of about 1e-5: a float32 solve asked for 1e-6 never gets
        there and reports every step as not converged).
      cg_maxiter: iteration limit of CG (hitting it is reported as CG_NOT_CONVERGED).
      max_step_displacement: largest displacement per step, in dr, that the neighbour list
        covers; a larger one stops the run (STEP_TOO_LARGE).
      skin: jax-md dr_threshold in dr.
      dt_max: upper bound of Δt (s), or None.
      projection_stabilisation: ε ≥ 0; with laplacian="projection" the PPE operator becomes
        D∘G + ε ρ0³ L (L of eq. 8), which damps D∘G's particle-scale null modes (measured in a
        still tank: CG 20-35 iterations instead of about 220; surface-corner swirls remain).
      gate: ``(rows, speed, t_stop)``: the solid particles `rows` (a tuple of indices: the
        wall and dummy lines of a gate, `_geometry.add_body`) move upwards at `speed` (m/s)
        from t = 0 until `t_stop` (s), then stay where they are. Their velocity enters the
        viscous term (no slip), the PPE source and the wall guard as that of a moving wall;
        their pairs with the other solids are not static and are left out (the gate and the
        bed are separate bodies). None: every solid is fixed.
      bed_guard: ``(xs, ys, x_lo, x_hi)``: the bed surface as a polyline that is a function of
        x, and the end-wall faces (x_hi None for an open end). After the correction a fluid
        particle found below the bed surface or beyond an end-wall face is put back onto it
        and loses its velocity into the wall; counted per step (StepInfo.guarded) and warned
        about (not in the paper; a safeguard, like wall_guard, against particles that slip
        between the wall particles of a slope: measured on the sill's lee slope).
      preconditioner: of the PPE's CG. "jacobi": the diagonal; "two_level" (Brookshaw operator
        only): Jacobi plus an additive coarse correction over square aggregates of particles
        (`_pressure.preconditioner`), whose dense coarse matrix of at most `coarse_size`
        aggregates is factorised once per step; "auto" (default): "two_level" with the
        Brookshaw operator from `AUTO_TWO_LEVEL_MIN` particles, else "jacobi". Same solution
        (to cg_rtol), fewer iterations: measured on PySPH's dam break (benchmarks/peer
        geometry, first 0.05 s), CG 195 -> 26 iterations and 115 -> 79 ms per step at 9.3k
        particles; 320 -> 37 and 571 -> 227 ms at 27.9k.
      coarse_size: the largest number of aggregates of "two_level"; the aggregate side is
        chosen from it and the particle count.
      static_solid_pairs: find the pairs between two solid particles once (walls and dummies
        never move; `_neighbors.SolidPairs`) instead of pruning and evaluating them with the
        rest of the pair table every step. Needs particles ordered fluid first
        (`NeighborSpec.fluid_rows`) and the Brookshaw operator; otherwise ignored. Same
        operator, same trajectory (to rounding: the PPE sums its terms in another order).
      wall_source: the divergence source of the wall rows of the PPE (with the divergence-free
        or mixed source; the density-invariant term is zero on solid rows either way). "full"
        (default) is ∇·u* at the wall particle from every velocity difference, as on fluid
        rows; "normal" keeps
        only the differences along the wall normal (`_operators.normal_divergence`). Fluid
        sliding along the discrete wall particles compresses the support of the wall particle
        ahead and opens that of the one behind, so with "full" the wall pressures brake
        tangential motion: a numerical wall friction, present with μ = 0. Measured: on the
        22° slope of tests/data/drain.toml (μ = 0) a one-particle film slides at
        0.06-0.16 m/s and 154 of 168 particles have left by 1.5 s (166 by 8 s) with "full";
        all 168 by 1.0 s with "normal". Martin & Moyce (a/dr = 10): with the divergence-free
        source and the leading particle the front runs further ahead of the data with
        "normal" (7.5 % against 4.2 %); with its case file (compression source, 2 % front)
        "normal" removes its late lag (3.0 % against 3.5 %; last five points +0.5 against
        −8.2 %); the hump at dr = 0.05 over
        9.5 s: Ritter 18.1 % (full 17.6 %), outflow 0.45 against 0.30 m², 5 lost particles
        against 16. Not the default: it changes the flood waves a lot and no measured data
        here decides between the two. "brookshaw" only (the projection operator implies its
        own divergence). In a still tank (Brookshaw, dr = 0.02, 1 s) it makes no difference
        (v_max 0.050 against 0.076 √(gH) at 1 s, 0.013 both in the middle).
    """

    dr: float
    dtype: str = "float64"
    viscosity: bool = True
    open_end_x: Optional[float] = None
    park: Optional[tuple] = None
    source: str = "divergence_free"
    laplacian: str = "brookshaw"
    wall_unknowns: str = "wetted"
    shifting: bool = False
    wall_guard: bool = True
    lost_particles: Optional[str] = None
    blow_up_speed: float = 20.0
    divergence_form: str = "difference"
    free_surface: str = "smooth"
    clamp_negative_pressure: bool = False
    cg_rtol: float = 0.0
    cg_maxiter: int = 1000
    max_step_displacement: float = 0.25
    skin: float = 0.6
    dt_max: Optional[float] = None
    projection_stabilisation: float = 0.0
    bed_guard: Optional[tuple] = None
    gate: Optional[tuple] = None
    wall_source: str = "full"
    preconditioner: str = "auto"
    coarse_size: int = 512
    static_solid_pairs: bool = True

    def __post_init__(self):
        def need(name, value, allowed):
            if value not in allowed:
                raise ValueError(f"SceneConfig.{name} = {value!r}; allowed: {', '.join(allowed)}")

        need("source", self.source, SOURCES)
        need("divergence_form", self.divergence_form, DIVERGENCE_FORMS)
        need("laplacian", self.laplacian, LAPLACIANS)
        need("wall_unknowns", self.wall_unknowns, ("density", "wetted"))
        need("wall_source", self.wall_source, WALL_SOURCES)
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
        if self.laplacian == "projection" and self.wall_source != "full":
            raise ValueError("SceneConfig.wall_source must be 'full' with laplacian="
                             "'projection': D∘G implies its own divergence on every row "
                             "(measured with 'normal': a still tank blows up at step 49)")
        if self.laplacian == "projection" and self.divergence_form != "difference":
            raise ValueError("SceneConfig.divergence_form must be 'difference' with "
                             "laplacian='projection' (its adjoint pair)")
        need("free_surface", self.free_surface, SURFACE_RULES)
        if self.free_surface == "kernel" and self.laplacian != "projection":
            raise ValueError("SceneConfig.free_surface = 'kernel' needs laplacian = "
                             "'projection': with no Dirichlet row the Brookshaw operator (8) "
                             "has the constant pressure as a null vector")
        need("dtype", self.dtype, ("float64", "float32"))
        if float(self.cg_rtol) == 0.0:
            object.__setattr__(self, "cg_rtol", 1e-6 if self.dtype == "float64" else 1e-4)
        for name in ("dr", "cg_rtol", "max_step_displacement", "skin"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"SceneConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not float(self.projection_stabilisation) >= 0:
            raise ValueError("SceneConfig.projection_stabilisation must be >= 0, got "
                             f"{self.projection_stabilisation!r}")
        if self.open_end_x is not None and self.park is None:
            raise ValueError("SceneConfig.park is required when open_end_x is set")
        if self.gate is not None:
            rows, speed, t_stop = self.gate
            if len(rows) == 0 or not float(speed) > 0 or not float(t_stop) > 0:
                raise ValueError(f"SceneConfig.gate = (rows, speed, t_stop) needs rows, speed "
                                 f"> 0 and t_stop > 0; got {len(rows)} rows, speed = {speed!r}, "
                                 f"t_stop = {t_stop!r}")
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
    taken: jax.Array  # False for the no-op steps after the chunk reached its target time


jax.tree_util.register_dataclass(
    StepInfo, data_fields=["dt", "cg_iterations", "cg_residual", "v_max", "n_surface", "lost",
                           "guarded", "rebuilt", "taken"], meta_fields=[])


def surface_weight(rho_star, rho_ref, params: Params, rule: str):
    """Weight s_i of the interior: 1 inside the fluid, 0 on the free surface (eq. 11).

    hard: s = 1[ρ* ≥ β ρ0_i]. smooth: a C¹ smoothstep of x = (ρ* − β ρ0_i)/(ε ρ0_i) over
    −1 ≤ x ≤ 1, exactly 1 in the bulk and exactly 0 well below the threshold, which tends to the
    hard rule as ε → 0. With the hard rule d(loss)/dβ is zero almost everywhere. kernel: 1
    everywhere (see `SceneConfig.free_surface`).
    """
    if rule == "kernel":  # no Dirichlet rows: the truncated support carries P = 0 outside
        return jnp.ones_like(rho_star)
    if rule == "hard":
        return (rho_star >= params.beta * rho_ref).astype(rho_star.dtype)
    x = (rho_star - params.beta * rho_ref) / (params.surface_width * rho_ref)
    t = jnp.clip(0.5 * (x + 1.0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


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
        gate_speed, gate_stop = float(config.gate[1]), float(config.gate[2])

    def full(a_rows, n):
        """Pad fluid-row results with zeros for the solid rows (which never move)."""
        pad = n - a_rows.shape[0]
        if pad == 0:
            return a_rows
        return jnp.concatenate([a_rows, jnp.zeros((pad,) + a_rows.shape[1:], a_rows.dtype)])

    def step(carry, params: Params, t_target):
        state, nbrs, code = carry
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
            if config.viscosity:
                p0 = ops.pairs(nbrs.idx[:nf], x, h)  # fluid rows only
                rho_n = full(ops.summation_density(p0, m, h), n)  # (12)
                rho_n = jnp.where(solid, state.rho_ref, rho_n)
                acc = acc + full(ops.viscous_acceleration(p0, m, u, rho_n, params.mu, eta),
                                 n)  # (13)
            u_star = jnp.where(fluid[:, None], u + acc * dt, 0.0)  # (14)
            x_star = jnp.where(fluid[:, None], x + u_star * dt, x)  # (15)
            if gate is not None:  # the gate over this step: its mean velocity, its new place
                lift = gate_speed * jnp.clip(gate_stop - state.time, 0.0, dt)
                v_gate = jnp.stack([jnp.zeros_like(lift), lift / dt])
                u_star = u_star.at[gate].set(v_gate)
                x_star = x_star.at[gate].add(v_gate * dt)
            moved = jnp.max(jnp.where(fluid, jnp.sum((x_star - x) ** 2, axis=1), 0.0))
            if gate is not None:  # the list covers the gate's motion too
                moved = jnp.maximum(moved, lift * lift)
            code = code | jnp.where(moved > step_limit**2, int(Code.STEP_TOO_LARGE), 0)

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
            s = surface_weight(rho_star, rho_lat, params, config.free_surface)
            # a wall particle with no fluid neighbour has an empty PPE row: always P = 0
            wet = jnp.concatenate([jnp.any(ops.gather(fluid, t.idx), axis=1)
                                   for t in tables]).astype(s.dtype)
            s = jnp.where(solid, wet if config.wall_unknowns == "wetted" else wet * s, s)
            s = jnp.where(unknown, s, 0.0)  # (11)

        with jax.named_scope("ppe"):
            rho_op = jnp.where(solid, state.rho_ref, rho_star)
            system, b, x0, scale = assemble_ppe(config, tables, state, u_star, rho_star, rho_op,
                                                s, fluid, params, dt, m, eta, x_star,
                                                solids if split else None)
            q, info = solve(system, b, x0)
            pressure = system.expand(s * q) * scale  # dummies copy their wall particle
            if config.clamp_negative_pressure:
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

        guarded = jnp.zeros((), jnp.int32)
        if config.bed_guard is not None:
            with jax.named_scope("bed_guard"):
                x_new, u_new, guarded = _bed_guard(config.bed_guard, x_new, u_new, fluid, dr)

        if config.shifting:
            with jax.named_scope("shift"):
                grad_c = full(ops.concentration_gradient(pf, m, rho_op, h, dr), n)
                shift = -params.shift_coefficient * h * h * grad_c
                surf = (s < 0.5)[:, None]
                nrm = grad_c / jnp.sqrt(jnp.sum(grad_c**2, axis=1, keepdims=True) + 1e-30)
                tangential = shift - jnp.sum(shift * nrm, axis=1, keepdims=True) * nrm
                shift = jnp.where(surf, tangential, shift)
                cap = 0.1 * dr
                size = jnp.sqrt(jnp.sum(shift**2, axis=1, keepdims=True) + 1e-30)
                shift = shift * jnp.minimum(1.0, cap / size)
                x_new = jnp.where(fluid[:, None], x_new + shift, x_new)

        active = state.active
        lo = jnp.asarray(spec.origin, x_new.dtype)
        hi = lo + jnp.asarray(spec.box, x_new.dtype)
        outside = fluid & jnp.any((x_new < lo) | (x_new >= hi), axis=1)
        lost_rule = config.lost_particles or ("remove" if config.park is not None else "stop")
        lost = outside if lost_rule == "remove" else jnp.zeros_like(outside)
        if config.open_end_x is not None:
            with jax.named_scope("outflow"):
                left = (fluid & (x_new[:, 0] > config.open_end_x)) | lost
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
            v_cfl = v_max if gate is None else jnp.maximum(v_max, gate_speed * moving)
            dt_next = params.cfl * dr / jnp.maximum(v_cfl, params.u_ref)  # (10)
            dt_next = jnp.minimum(dt_next, 0.25 * jnp.sqrt(h / params.g))  # body-force limit
            if config.viscosity:
                dt_next = jnp.minimum(dt_next, 0.125 * h * h * params.rho0 / jnp.maximum(
                    params.mu, 1e-30))
            if config.dt_max is not None:
                dt_next = jnp.minimum(dt_next, config.dt_max)
            dt_next = jax.lax.stop_gradient(dt_next)

        with jax.named_scope("checks"):
            finite = (jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(u_new))
                      & jnp.all(jnp.isfinite(pressure)))
            code = code | jnp.where(finite, 0, int(Code.NONFINITE))
            code = code | jnp.where(v_max > config.blow_up_speed * params.u_ref,
                                    int(Code.BLOW_UP), 0)
            if lost_rule == "stop":
                code = code | jnp.where(jnp.any(outside), int(Code.LEFT_DOMAIN), 0)
            code = code | jnp.where(jnp.any(lost), int(Code.LOST_PARTICLES), 0)

        new = state.replace(
            position=x_new, velocity=u_new, pressure=pressure, density=rho_star,
            active=active, time=state.time + dt, dt=dt_next.astype(state.dt.dtype),
            step=state.step + 1,
        )
        info_out = StepInfo(dt, info.iterations, info.residual, v_max,
                            jnp.sum((s < 0.5) & fluid).astype(jnp.int32),
                            jnp.sum(lost).astype(jnp.int32), guarded, rebuilt,
                            jnp.asarray(True))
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
                 x_star, solids=None):
    """The PPE (17)-(19) at the predicted positions `x_star`: ``(system, b, x0, scale)``.

    `tables`: the 2h pair table of all rows, or (with `solids`) those of the fluid rows and
    of the solid rows with their fluid neighbours. Solve ``system.matvec(q) = b`` (from
    ``x0``); the pressure is ``system.expand(s * q) * scale``.
    """
    solid = state.kind != Kind.FLUID
    rhs = jnp.zeros_like(rho_star)

    def rows(fn, *args):  # fn on every table, stacked over the rows
        return jnp.concatenate([fn(t, *args) for t in tables])

    if config.source in ("mixed", "divergence_free", "compression"):
        # solid-solid pairs add nothing here: both velocities are zero
        div = rows(ops.divergence, m, u_star, rho_op, config.divergence_form)
        if config.wall_source == "normal":
            div = jnp.where(solid, rows(ops.normal_divergence, m, u_star, rho_op,
                                        state.normal), div)
        rhs = rhs + div / dt
    if config.source in ("mixed", "density_invariant", "compression"):
        alpha = 1.0 if config.source == "density_invariant" else params.source_relaxation
        drho = (state.rho_ref - rho_star) / (state.rho_ref * dt * dt)  # (19)
        if config.source == "compression":
            drho = jnp.minimum(drho, 0.0)  # compressed particles only
        rhs = rhs + alpha * jnp.where(solid, 0.0, drho)  # solids: their support is partial
    if config.laplacian == "brookshaw":
        a = [ops.laplacian_weights(t, m, rho_op, eta) for t in tables]  # (8)
        system = PPESystem(tables[0].idx, a[0], s, state.mirror)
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
                                                                float(config.gate[1]))
    dt0 = float(params.cfl) * config.dr / speed  # (10); a gate's speed counts
    return ParticleState(
        position=pos, velocity=vel, pressure=jnp.zeros((n,), dtype),
        density=rho_ref, rho_ref=rho_ref, kind=kind,
        active=jnp.ones((n,), bool), mirror=jnp.asarray(geometry.mirror, jnp.int32),
        normal=jnp.asarray(geometry.normal, dtype),
        time=jnp.asarray(0.0, dtype), dt=jnp.asarray(dt0, dtype),
        step=jnp.asarray(0, jnp.int32),
    )
