"""The differentiable forward run of a scene to observation points (the calibration's
driver), and the differentiable level it observes.

1. `smooth_level` — a differentiable water level. The depth at x is the fluid area per unit
   length of channel,

       d(x) = Σ_j  dr² · K(x − x_j)  /  Σ_c dr · K(x − x_c),        level(x) = bed(x) + d(x),

   summed over the active fluid particles j (each carries the area dr² of its mass ρ0 dr²),
   with K the normalised 1D cubic B-spline (the M4 kernel: K(u) = 2/(3w) M4(|u|/w), ∫K = 1,
   support ±2w) of width w = `level_width`·dr. The denominator runs over the fixed column
   centres x_c = x_lo + (c + ½) dr of the channel [x_lo, x_hi]; it is exactly 1 in the
   interior (see below) and corrects the truncated support within 2w of an end wall. It does
   not depend on the particles or the parameters.
   Accuracy (measured, `tests/test_calibrate.py`): on a flat layer on the initial lattice the
   numerator and the denominator share the same column sum, so the estimate is n·dr to
   round-off (|error| < 1e-15 m) for any w, end walls included. For integer w/dr the B-spline
   is moreover a partition of unity for any offset (Σ_c dr K(x − c·dr − a) = 1), so a layer
   shifted off the columns is still exact in the interior; for w = 1.2 dr (= h) it is not
   (the column sum ripples by 0.18 %, a shifted layer is off by 0.26 %). Default w = 2 dr: on
   the small column collapse of the tests the misfit over μ was non-monotone with w = dr
   (plateaus and bumps of 0.2 mm, particle noise at the front) and smooth and monotone on
   both sides of the truth with w = 2 dr. Once the particles leave the lattice the estimate
   carries their disorder as noise, smoothed over ±2w. It is the *equivalent depth*: where
   the surface overturns (a plunging jet, a cavity) it is the area per length, not the upper
   surface, so compare it only with single-valued profiles (`spheric_test5_data` drops the
   overturned parts).
   The kernel-sum level of `_reading.level` (a threshold crossing on a grid) is not
   differentiable (a max over a data-dependent set) and is not used here.

2. `Rollout` / `rollout` — a differentiable forward run that returns levels at observation
   points (t_p, x_p). The time step is fixed in advance: each interval between consecutive
   observation times is cut into the fewest equal steps no longer than `dt_max`, so every
   observation time is hit exactly and the schedule does not depend on the parameters (the
   step's own CFL rule (10) is still computed and reported in `RolloutInfo.dt_rule`; a run
   whose fixed step exceeds it by more than 5 % warns). The step is `make_step` as the
   forward runs use it, including the neighbour list (integer indices carried, never
   differentiated) and the CG solve, which `lax.custom_linear_solve` differentiates
   implicitly (an adjoint CG solve, no unrolled iterations). Checkpointing policies:
     "none"  plain `lax.scan`: reverse mode stores every step's residuals (memory ∝ N steps);
     "step"  `jax.checkpoint` per step: stores each step's input carry, recomputes the step
             in the backward pass (memory ∝ N small carries, one extra forward);
     "sqrt"  nested scans: ⌈N/L⌉ segments of L ≈ √N steps; each segment is checkpointed and
             so is each step inside it. The backward pass stores ⌈N/L⌉ segment carries, then,
             segment by segment, L step carries and one step's residuals: memory ∝ 2√N small
             carries (sub-linear), two extra forwards. Steps padding the last segment are
             no-ops (`lax.cond`). With ``inner_checkpoint=False`` the steps inside a segment
             are not checkpointed (one extra forward, but L steps of full residuals).

   Measured (benchmarks/gradient_cost.py, 5k particles): a step's full residuals are about
   60× its carry (the pair tables), so "none" is out of reach beyond a few tens of steps
   (127 MB per step), "step" grows by one carry (about 2 MB, mostly the neighbour list) per
   step, and "sqrt" stays within a few hundred MB at 4000 steps.

   All three give the same numbers (tested to 1e-10 relative). The tables are allocated with
   head room (`capacity_factor`) and are not grown during a rollout: any overflow, and any
   fatal code, makes `Rollout.check` raise `RolloutError` (a result from an overflowed table
   is never used).

`BatchRollout` runs several experiments (the padded layout of `_layout.stack_scenes`) as one
vmapped rollout; with several devices the member axis is sharded (`_driver.MemberAxis`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _kernels as K
from . import _neighbors as nb
from . import _reading
from ._driver import MemberAxis, make_chunk, size_tables, stack_lists, tree_take
from ._layout import SceneBatch, stack_scenes
from ._pressure import make_cg_solve
from ._results import FATAL, RECOVERABLE, Code, describe
from ._scenes import bed_elevation
from ._state import Kind, Params
from ._step import make_step, surface_weight

CHECKPOINTS = ("none", "step", "sqrt")
_STOP = int(RECOVERABLE | FATAL)


class RolloutError(RuntimeError):
    """A differentiable rollout overflowed a table or hit a fatal code; its result is invalid."""

    def __init__(self, code: int, detail: str = ""):
        self.code = Code(int(code))
        msg = f"rollout invalid: {describe(code)}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class CFLWarning(UserWarning):
    """The fixed time step of a rollout exceeded the step's CFL rule (10)."""


# -- 1. smooth level ---------------------------------------------------------------------------

def depth_kernel(u, width):
    """Normalised 1D cubic B-spline, K(u) = 2/(3w)·M4(|u|/w), ∫K du = 1, support |u| < 2w."""
    q = jnp.abs(u) / width
    inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
    outer = 0.25 * jnp.clip(2.0 - q, 0.0) ** 3
    return (2.0 / (3.0 * width)) * jnp.where(q < 1.0, inner, outer)


@dataclasses.dataclass(frozen=True)
class LevelGauge:
    """The smooth level estimator of the module docstring, for one channel.

    Attributes:
      dr: particle spacing (m); each fluid particle carries the area dr².
      x_range: ``(x_lo, x_hi)`` of the channel the fluid can occupy (end walls).
      width: kernel width w in units of dr (default 2; see the module docstring).
      bed: bed elevation, a callable ``bed(x)`` (jnp) or None for a flat bed at y = 0.
    """

    dr: float
    x_range: tuple
    width: float = 2.0
    bed: Optional[Callable] = None

    def columns(self):
        lo, hi = self.x_range
        n = max(1, int(round((hi - lo) / self.dr)))
        return lo + (np.arange(n) + 0.5) * (hi - lo) / n

    def normaliser(self, x):
        """Σ_c dr K(x − x_c) over the channel's column centres (host, numpy-compatible)."""
        xc = jnp.asarray(self.columns())
        w = self.width * self.dr
        return jnp.sum(self.dr * depth_kernel(jnp.asarray(x)[..., None] - xc, w), axis=-1)

    def depth(self, x, position_x, weight):
        """d(x) for stations ``x[P]`` from particle abscissae ``position_x[..., N]`` and weights
        ``weight[..., N]`` (1 for active fluid, 0 otherwise); broadcasts over leading axes."""
        w = self.width * self.dr
        k = depth_kernel(x[..., None] - position_x, w)
        num = self.dr * self.dr * jnp.sum(weight * k, axis=-1)
        return num / self.normaliser(x).astype(num.dtype)

    def level(self, x, position_x, weight):
        d = self.depth(x, position_x, weight)
        return d if self.bed is None else d + self.bed(x)


def smooth_level(state, x, dr, x_range, width=2.0, bed=None):
    """Differentiable water level at stations `x` from a `ParticleState` (see module doc)."""
    gauge = LevelGauge(float(dr), tuple(float(v) for v in x_range), float(width), bed)
    x = jnp.asarray(x, state.position.dtype)
    wt = ((state.kind == Kind.FLUID) & state.active).astype(state.position.dtype)
    return gauge.level(x, state.position[:, 0], wt)


def scene_bed(scene) -> Optional[Callable]:
    """The bed elevation of a scene built from a case with a bumpy bed, traceable: ``bed(x)``
    (`_scenes.bed_elevation` of the channel polyline in ``scene.info["bed"]``, in jax.numpy);
    None for a flat bed or a scene without a case (a column collapse, a tank)."""
    info = getattr(scene, "info", None) or {}
    if not (info.get("geometry") or {}).get("bed"):
        return None
    return functools.partial(bed_elevation, info["bed"], xp=jnp)


def gauge_for(scene, width=2.0, bed="scene", x_range=None) -> LevelGauge:
    """A `LevelGauge` for a scene: channel ends from the outer x extent of its solid polylines
    (the tank's walls), unless `x_range` is given. `bed`: "scene" (default) the scene's own bed
    (`scene_bed`: levels above the datum, as a case's data are), None a flat bed at y = 0 (the
    gauge reads depths), or a traceable ``bed(x)``."""
    if isinstance(bed, str) and bed == "scene":
        bed = scene_bed(scene)
    elif bed is not None and not callable(bed):
        raise ValueError(f"bed = {bed!r}: allowed 'scene' (the scene's own bed), None (a flat "
                         "bed at y = 0) or a traceable callable bed(x)")
    if x_range is None:
        pts = np.concatenate([np.asarray(p) for p in scene.geometry.polylines])
        x_range = (float(pts[:, 0].min()), float(pts[:, 0].max()))
    return LevelGauge(float(scene.config.dr), tuple(float(v) for v in x_range), float(width),
                      bed)


# -- 2. differentiable rollout -----------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RolloutInfo:
    """Diagnostics of a rollout (per-step arrays have one entry per scheduled step).

    Attributes:
      code: `Code` bit mask OR-ed over all steps (0 = clean).
      dt: the fixed step used (s).
      dt_rule: the step's own CFL rule (10) after each step (s).
      cg_iterations: forward CG iterations per step.
      v_max: largest fluid speed after each step (m/s).
      n_partial: fluid particles with a smooth surface weight strictly between 0 and 1.
      n_flipped: fluid particles whose classification (weight < ½: free surface) changed
        from the previous step.
      time: simulated time at the end.
    """

    code: jax.Array
    dt: jax.Array
    dt_rule: jax.Array
    cg_iterations: jax.Array
    v_max: jax.Array
    n_partial: jax.Array
    n_flipped: jax.Array
    time: jax.Array


jax.tree_util.register_dataclass(
    RolloutInfo, data_fields=["code", "dt", "dt_rule", "cg_iterations", "v_max", "n_partial",
                              "n_flipped", "time"], meta_fields=[])


def schedule(t_start: float, times: Sequence[float], dt_max: float):
    """Fixed-step schedule to the strictly increasing observation `times` (s).

    Returns ``(dt[N], obs[N])``: the step lengths, and for each step the index of the time it
    ends on (len(times) where it ends on none). Each interval is cut into ceil(Δ/dt_max) equal
    steps, so every time is hit exactly; a time equal to `t_start` takes no step (its
    observation is the start state).
    """
    times = np.asarray(times, float)
    if np.any(np.diff(times) <= 0):
        raise ValueError("observation times must be strictly increasing")
    if not dt_max > 0:
        raise ValueError(f"dt_max must be > 0, got {dt_max!r}")
    dts, obs = [], []
    t = float(t_start)
    for k, tk in enumerate(times):
        gap = tk - t
        if gap < -1e-12 * max(1.0, abs(t)):
            raise ValueError(f"observation time {tk} lies before the start time {t}")
        if gap <= 1e-12 * max(1.0, abs(t)):
            if dts:
                raise ValueError(f"observation time {tk} repeats")
            continue  # an observation of the start state
        m = int(math.ceil(gap / dt_max - 1e-9))
        dts.extend([gap / m] * m)
        obs.extend([len(times)] * (m - 1) + [k])
        t = float(tk)
    return np.asarray(dts), np.asarray(obs, np.int32)


class Rollout:
    """A compiled-once differentiable forward run of a scene to observation points.

    Args:
      scene: a `Scene` (its state is the start; its config decides the static choices).
      t_obs, x_obs: ``[M]`` observation points (s, m); `__call__` returns ``levels[M]``.
      checkpoint: "none", "step" or "sqrt" (module docstring).
      dt_max: longest fixed step (s); default: the scene's `SceneConfig.dt_max`, else
        cfl·dr / (2 u_ref) (a front moving at 2 u_ref ≈ 2 sqrt(g H), the dam-break limit).
      capacity_factor: head room of the neighbour, cell and pair tables over their initial
        need (they are not grown during a rollout; an overflow raises in `check`).
      segment_length: steps per checkpointed segment for "sqrt" (default ceil(sqrt(N))).
      inner_checkpoint: for "sqrt", also checkpoint each step inside a segment (default).
      level_width, bed, x_range: of the `LevelGauge` (`gauge_for`; by default the scene's own
        bed, so that the levels are above the datum like a case's data).
      cg_rtol: override the scene's CG tolerance (the adjoint solve uses the same).
      y_obs: ``[M]`` optional heights (m): where finite, the observation is a pressure sensor
        at (x_obs, y_obs), and `levels` returns its piezometric level y + p/(ρ0 g) (m; the
        `_reading.probe_pressure` of the runs), so that a pressure series and levels share
        one loss in metres; NaN (or no `y_obs`) observes the water level at x_obs.
    """

    def __init__(self, scene, t_obs, x_obs, checkpoint: str = "none", dt_max=None,
                 capacity_factor: float = 1.5, segment_length: Optional[int] = None,
                 level_width: float = 2.0, bed="scene", x_range=None, cg_rtol=None,
                 params: Optional[Params] = None, inner_checkpoint: bool = True, y_obs=None):
        self._configure(scene.config, scene.spec, checkpoint, cg_rtol)
        config = self.config
        p = scene.params if params is None else params
        state = scene.state
        t_obs = np.asarray(t_obs, float).ravel()
        x_obs = np.asarray(x_obs, float).ravel()
        if t_obs.shape != x_obs.shape:
            raise ValueError(f"t_obs and x_obs differ in shape: {t_obs.shape} vs {x_obs.shape}")
        self.t_obs, self.x_obs = t_obs, x_obs
        self._set_probes(y_obs)
        self._set_schedule(float(state.time), dt_max, [p])
        self.gauge = gauge_for(scene, level_width, bed, x_range)
        kind = np.asarray(state.kind)
        self.fluid_index = np.flatnonzero(kind == int(Kind.FLUID))
        nb.check_fluid_rows(self.spec, state)
        # tables with head room, never grown inside the rollout; walls and dummies never
        # move: their mutual pairs are found once
        tables = size_tables(self.spec, config, np.asarray(state.position)[None],
                             [float(p.h_over_dr)], pair_factor=capacity_factor,
                             headroom=capacity_factor, solid_state=state)
        self.nbrs = tables.lists[0]
        self.pair_capacity, self.solids = tables.capacities.pairs, tables.solids
        self.state = state
        self._build_step(segment_length, inner_checkpoint)

    def _configure(self, config, spec, checkpoint, cg_rtol):
        """The scene config (with the rollout's own `cg_rtol`, if given) and checkpointing."""
        if checkpoint not in CHECKPOINTS:
            raise ValueError(f"checkpoint = {checkpoint!r}; allowed: {', '.join(CHECKPOINTS)}")
        if cg_rtol is not None:
            config = dataclasses.replace(config, cg_rtol=float(cg_rtol))
        self.config, self.spec, self.checkpoint = config, spec, checkpoint
        self.dtype = config.jdtype

    def _set_probes(self, y_obs):
        """The pressure sensors among the observations: ``probes[Q, 2]`` (the distinct
        (x, y) of the points with a finite height) and ``probe_of[M]`` (each point's sensor,
        -1 for a level)."""
        m = self.t_obs.shape
        y = np.full(m, np.nan) if y_obs is None else np.asarray(y_obs, float).ravel()
        if y.shape != m:
            raise ValueError(f"y_obs has shape {y.shape}; the observations have {m}")
        sensor = np.isfinite(y)
        self.probes, which = np.unique(np.stack([self.x_obs[sensor], y[sensor]], axis=1),
                                       axis=0, return_inverse=True)
        self.probe_of = np.full(m, -1, np.int32)
        self.probe_of[sensor] = np.asarray(which).ravel()
        self.y_obs = y

    def _set_schedule(self, t0, dt_max, params_list):
        """The fixed-step schedule from t0 through the unique times of `self.t_obs`: by
        default Δt ≤ cfl·dr/(2 u_ref), the smallest over `params_list`."""
        if dt_max is None:
            dt_max = self.config.dt_max
        if dt_max is None:
            dt_max = min(float(p.cfl) * self.config.dr / (2.0 * float(p.u_ref))
                         for p in params_list)
        self.dt_max = float(dt_max)
        self.times = np.unique(self.t_obs)
        self.slot = np.searchsorted(self.times, self.t_obs).astype(np.int32)
        self.dts, self.obs = schedule(t0, self.times, self.dt_max)
        self.n_steps = len(self.dts)
        if self.n_steps == 0:
            raise ValueError("no steps to take: every observation time is the start time")

    def _build_step(self, segment_length, inner_checkpoint):
        """The compiled-once step (with the rollout's solve) and the checkpoint segments."""
        if segment_length is None:
            segment_length = int(math.ceil(math.sqrt(self.n_steps)))
        self.segment_length = max(1, min(int(segment_length), self.n_steps))
        self.inner_checkpoint = bool(inner_checkpoint)
        self._step = make_step(self.config, self.spec, self.pair_capacity,
                               solve=make_cg_solve(self.config.cg_rtol, self.config.cg_maxiter),
                               solids=self.solids)
        self._jitted = None

    # -- the pure function -----------------------------------------------------------------
    def levels(self, params: Params, state=None, nbrs=None):
        """``(levels[M], RolloutInfo)``: pure, jit- and grad-able in `params`."""
        state = self.state if state is None else state
        nbrs = self.nbrs if nbrs is None else nbrs
        buf, info = self.trajectory(params, state, nbrs)
        bx, bw = buf[0], buf[1]
        slot = jnp.asarray(self.slot)
        dtype = state.position.dtype
        xq = jnp.asarray(self.x_obs, dtype)
        out = self.gauge.level(xq, bx[slot], bw[slot])
        if len(self.probes):  # pressure sensors: their piezometric level y + p/(ρ0 g)
            which = np.maximum(self.probe_of, 0)
            head = (jnp.asarray(np.nan_to_num(self.y_obs), dtype)
                    + buf[2][slot, which] / (params.rho0 * params.g))
            out = jnp.where(jnp.asarray(self.probe_of >= 0), head, out)
        return out, info

    def trajectory(self, params: Params, state, nbrs):
        """``((x[S+1, F], w[S+1, F]), RolloutInfo)``: the x of the particles of
        `fluid_index` and their weights (1 active, 0 left) at each of the S observation
        times (slot S is scratch), for the gauge; with pressure sensors (`y_obs`) a third
        buffer ``p[S+1, Q]``, the pressure at each. Pure, vmap- and grad-able. The steps are
        the drivers' one chunk scan (`_driver.make_chunk`) on the fixed schedule."""
        dtype = state.position.dtype
        fidx = jnp.asarray(self.fluid_index)
        n_slots = len(self.times)
        rho_lat = K.lattice_density(params.h_over_dr, params.rho0)
        fluid = state.kind == Kind.FLUID

        def weights_of(st):
            return surface_weight(st.density, rho_lat, params, self.config.free_surface)

        probes = jnp.asarray(self.probes, dtype)
        h = params.h_over_dr * self.config.dr

        def sensors(st):
            live = (fluid & st.active).astype(dtype)
            return _reading.probe_pressure(st.position, st.pressure, live, probes, h, xp=jnp)

        def observe(extra, st, info, x):
            """The snapshot at the step's observation slot, and the step's diagnostics."""
            buf, surf = extra
            bx, bw = buf[0], buf[1]
            s = weights_of(st)
            live = fluid & st.active
            partial = jnp.sum(live & (s > 0) & (s < 1)).astype(jnp.int32)
            now = s < 0.5
            flipped = jnp.sum(live & (now != surf)).astype(jnp.int32)
            k = x["obs"]
            bx = lax.dynamic_update_index_in_dim(bx, st.position[fidx, 0], k, 0)
            bw = lax.dynamic_update_index_in_dim(bw, st.active[fidx].astype(dtype), k, 0)
            buf = (bx, bw)
            if len(self.probes):
                buf += (lax.dynamic_update_index_in_dim(extra[0][2], sensors(st), k, 0),)
            return (buf, now), (st.dt, info.cg_iterations, info.v_max, partial, flipped)

        x0 = state.position[fidx, 0]
        w0 = state.active[fidx].astype(dtype)
        # slot n_slots is the scratch slot written by steps that reach no observation time
        buf0 = (jnp.broadcast_to(x0, (n_slots + 1,) + x0.shape),
                jnp.broadcast_to(w0, (n_slots + 1,) + w0.shape))
        if len(self.probes):
            p0 = sensors(state)
            buf0 += (jnp.broadcast_to(p0, (n_slots + 1,) + p0.shape),)
        extra0 = (buf0, weights_of(state) < 0.5)
        xs = {"dt": jnp.asarray(self.dts, dtype), "obs": jnp.asarray(self.obs, jnp.int32)}
        code0 = jnp.asarray(0, jnp.int32)

        if self.checkpoint in ("none", "step"):
            chunk = make_chunk(self._step, self.n_steps, remat=self.checkpoint == "step",
                               observe=observe)
            st_end, _, code, _, (buf, _), diag = chunk(state, nbrs, params, xs=xs,
                                                       code=code0, extra=extra0)
        else:
            seg = self.segment_length
            n_seg = int(math.ceil(self.n_steps / seg))
            pad = n_seg * seg - self.n_steps
            padded = {"dt": jnp.concatenate([xs["dt"], jnp.full((pad,), xs["dt"][-1], dtype)]),
                      "obs": jnp.concatenate([xs["obs"], jnp.full((pad,), n_slots, jnp.int32)]),
                      "valid": jnp.concatenate([jnp.ones(self.n_steps, bool),
                                                jnp.zeros(pad, bool)])}
            chunk = make_chunk(self._step, seg, remat=self.inner_checkpoint, observe=observe)

            @jax.checkpoint
            def segment(carry, x):
                st, nl, code, extra = carry
                st, nl, code, _, extra, out = chunk(st, nl, params, xs=x, code=code,
                                                    extra=extra)
                return (st, nl, code, extra), out

            shaped = {k: v.reshape((n_seg, seg)) for k, v in padded.items()}
            (st_end, _, code, (buf, _)), diag = lax.scan(
                segment, (state, nbrs, code0, extra0), shaped)
            diag = tuple(d.reshape((-1,))[: self.n_steps] for d in diag)

        info = RolloutInfo(code, jnp.asarray(self.dts, dtype), diag[0], diag[1], diag[2],
                           diag[3], diag[4], st_end.time)
        return buf, info

    __call__ = levels

    # -- host-side helpers -----------------------------------------------------------------
    def check(self, info: RolloutInfo, what: str = "rollout"):
        """Raise `RolloutError` on any table overflow or fatal code; warn on CG limits and on
        a fixed step above the CFL rule."""
        code = int(info.code)
        if code & _STOP:
            hint = ("raise capacity_factor" if code & int(RECOVERABLE) else
                    "lower dt_max or change the parameters")
            raise RolloutError(code, f"{what}, {self.n_steps} fixed steps; {hint}")
        if code & Code.CG_NOT_CONVERGED:
            warnings.warn(f"{what}: {describe(Code.CG_NOT_CONVERGED)}", UserWarning,
                          stacklevel=3)
        ratio = float(np.max(np.asarray(info.dt) / np.asarray(info.dt_rule)))
        if ratio > 1.05:
            warnings.warn(f"{what}: the fixed step is {ratio:.2f}x the CFL rule (10) at its "
                          "worst; lower dt_max", CFLWarning, stacklevel=3)
        return info

    def run(self, params: Params):
        """Jitted forward run with `check`: ``(levels as numpy, RolloutInfo)``."""
        if self._jitted is None:
            self._jitted = jax.jit(lambda p, s, n: self.levels(p, s, n))
        lv, info = self._jitted(params, self.state, self.nbrs)
        self.check(info)
        return np.asarray(lv), info


def rollout(scene, params: Params, t_obs, x_obs, checkpoint: str = "none", **kwargs):
    """Differentiable forward run: levels at the observation points ``(t_obs[M], x_obs[M])``.

    Returns ``(levels[M], RolloutInfo)``. Traceable in `params` (use it inside `jax.grad`);
    called with concrete values it also checks the result (`Rollout.check`: raises
    `RolloutError` on any overflow or fatal code). Builds a `Rollout` each call (host work:
    table allocation); for repeated calls build a `Rollout` once. Keyword arguments: those
    of `Rollout`.
    """
    ro = Rollout(scene, t_obs, x_obs, checkpoint=checkpoint, params=params, **kwargs)
    lv, info = ro.levels(params)
    if not isinstance(info.code, jax.core.Tracer):
        ro.check(info)
    return lv, info


class BatchRollout(Rollout):
    """A `Rollout` of several experiments at once: ``levels(params)`` returns the levels of
    every member at its own observation points, concatenated in member order.

    The members advance together on one fixed-step schedule through the union of their
    observation times (so every member's times are hit exactly), as ``jax.vmap`` of
    `Rollout.trajectory` over (member params, state, neighbour list), one compile for all;
    with several `devices` the member axis is sharded with ``shard_map`` over a one-dimensional
    mesh (axis "batch"), each device advancing its own members with no communication (the
    batch is padded with copies of member 0, whose levels are dropped). The neighbour lists
    rebuild together (`_driver.synced_update`).

    Args:
      experiments: a `SceneBatch`, or scenes to `stack_scenes`.
      observations: per member ``(t_obs[M_i], x_obs[M_i])``.
      shared: the `Params` fields that `levels(params)` sets for every member (the
        calibrated ones); the other fields are each member's own (its scene's params).
      devices: devices to shard the members over (default: all local devices if several).
      gauges: per member `gauge_for` keyword arguments (``width``, ``bed``, ``x_range``;
        by default each member's own bed).
      Other arguments as `Rollout`; `dt_max` defaults to the smallest member default.
    """

    def __init__(self, experiments, observations, shared: Sequence[str] = ("beta", "mu"),
                 checkpoint: str = "none", dt_max=None, capacity_factor: float = 1.5,
                 segment_length: Optional[int] = None, gauges: Optional[Sequence] = None,
                 cg_rtol=None, inner_checkpoint: bool = True,
                 devices: Optional[Sequence] = None):
        batch = experiments if isinstance(experiments, SceneBatch) else stack_scenes(experiments)
        self._configure(batch.config, batch.spec, checkpoint, cg_rtol)
        if len(observations) != batch.n:
            raise ValueError(f"{len(observations)} observation sets for {batch.n} experiments")
        fields = {f.name for f in dataclasses.fields(Params)}
        unknown = [s for s in shared if s not in fields]
        if unknown:
            raise ValueError(f"unknown shared parameter(s) {unknown}; Params fields: "
                             f"{', '.join(sorted(fields))}")
        self.batch, self.shared = batch, tuple(shared)
        obs = []
        for i, (t, x) in enumerate(observations):
            t, x = np.asarray(t, float).ravel(), np.asarray(x, float).ravel()
            if t.shape != x.shape or t.size == 0:
                raise ValueError(f"experiment {i}: t_obs and x_obs must be equally long and "
                                 f"non-empty (got {t.shape} and {x.shape})")
            obs.append((t, x))
        self.member_obs = obs
        self.t_obs = np.concatenate([t for t, _ in obs])
        self.x_obs = np.concatenate([x for _, x in obs])
        self.member_of = np.concatenate([np.full(len(t), i) for i, (t, _) in enumerate(obs)])
        self._set_probes(None)  # levels only: a joint fit reads no pressure sensors
        self._set_schedule(float(batch.state.time[0]), dt_max,
                           [sc.params for sc in batch.scenes])
        self.member_slot = [np.searchsorted(self.times, t).astype(np.int32) for t, _ in obs]
        gauges = gauges or [{}] * batch.n
        self.gauges = [gauge_for(sc, **dict(gauges[i])) for i, sc in enumerate(batch.scenes)]
        self.fluid_index = np.arange(batch.fluid_slots)

        # devices and padding of the member axis
        self.axis = MemberAxis(batch.n, devices)
        self.devices = self.axis.devices
        self.n_members, self.n_padded = batch.n, self.axis.n_padded
        take = jnp.asarray(list(range(batch.n)) + [0] * self.axis.pad)
        state = tree_take(batch.state, take)
        self.member_params = tree_take(batch.params, take)

        # tables with head room, never grown inside the rollout; the experiments' walls
        # differ: one table over all rows (no static solid pairs)
        tables = size_tables(self.spec, self.config, np.asarray(state.position),
                             np.asarray(self.member_params.h_over_dr),
                             live=list(range(batch.n)), pair_factor=capacity_factor,
                             headroom=capacity_factor)
        nbrs = stack_lists(tables.lists, int(state.position.shape[1]), self.spec.skin)
        self.pair_capacity, self.solids = tables.capacities.pairs, None
        self._build_step(segment_length, inner_checkpoint)

        self._batched = self.axis.map(self.trajectory, jit=False)
        self.sharding = self.axis.sharding
        state, nbrs, self.member_params = self.axis.place(state, nbrs, self.member_params)
        self.state, self.nbrs = state, nbrs

    def params_of(self, params: Params) -> Params:
        """The member `Params` batch: `shared` fields from `params`, the rest each member's."""
        b = self.member_params
        return b.replace(**{f: jnp.broadcast_to(jnp.asarray(getattr(params, f),
                                                            getattr(b, f).dtype),
                                                getattr(b, f).shape)
                            for f in self.shared})

    def levels(self, params: Params, state=None, nbrs=None):
        """``(levels[ΣM_i], RolloutInfo with [B] leading axes)``: pure, jit- and grad-able in
        the shared fields of `params` (padding members dropped)."""
        state = self.state if state is None else state
        nbrs = self.nbrs if nbrs is None else nbrs
        (bx, bw), info = self._batched(self.params_of(params), state, nbrs)  # levels only
        out = []
        for i, gauge in enumerate(self.gauges):
            t, x = self.member_obs[i]
            s = jnp.asarray(self.member_slot[i])
            out.append(gauge.level(jnp.asarray(x, bx.dtype), bx[i][s], bw[i][s]))
        info = jax.tree_util.tree_map(lambda a: a[: self.n_members], info)
        return jnp.concatenate(out), info

    __call__ = levels

    def check(self, info: RolloutInfo, what: str = "rollout"):
        """`Rollout.check` for every member, naming the experiment that failed."""
        for i in range(self.n_members):
            Rollout.check(self, jax.tree_util.tree_map(lambda a: a[i], info),
                          f"{what}, experiment {i}")
        return info

    def member_levels(self, levels) -> list:
        """Split concatenated levels into the members' ``[M_i]`` arrays."""
        levels = np.asarray(levels)
        return [levels[self.member_of == i] for i in range(self.n_members)]
