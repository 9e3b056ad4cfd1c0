"""Time loop: `lax.scan` chunks of steps, with host work (overflow recovery, output, progress)
only between chunks.

A chunk runs at most `chunk_steps` steps towards a target time and stops exactly on it, so
outputs fall on the requested times: when less than two CFL steps remain they are split evenly
(no step shorter than half the CFL step; a sliver of a step would report a pressure inflated by
the divergence the previous step left, over the tiny Δt). Steps after the target, or
after a step that raised a stop bit, are no-ops (`lax.cond`), and a step that raised a stop bit
returns the state it started from: the chunk therefore hands back the last good state.

On a recoverable code (neighbour, cell or pair table overflow) the host grows what overflowed
by `GROWTH`, warns, and continues from that last good state, so the failing step is recomputed
with the larger table and no result ever comes from an overflowed one. On a fatal code the run
stops with `SimulationError` (step, time, cause), keeping the last good state.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
import warnings
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _kernels as K
from . import _neighbors as nb
from ._results import FATAL, RECOVERABLE, Code, SimulationError, describe
from ._state import ParticleState, Params
from ._step import SceneConfig, StepInfo, make_step

STOP = int(RECOVERABLE | FATAL)


class CapacityWarning(UserWarning):
    """A neighbour/cell/pair table overflowed and was grown; the affected steps were rerun."""


class ConvergenceWarning(UserWarning):
    """A pressure solve stopped at its iteration limit."""


class GuardWarning(UserWarning):
    """Fluid particles crossed the bed surface or an end-wall face and were put back."""


class LostWarning(UserWarning):
    """Fluid particles left the domain box and were removed (and counted)."""


def make_chunk(step, n_steps: int, remat: bool = False):
    """Scan `step` over at most `n_steps` steps towards ``t_target``.

    Returns ``chunk(state, nbrs, params, t_target) -> (state, nbrs, code, StepInfo[n_steps])``.
    """
    if remat:
        step = jax.checkpoint(step)

    def chunk(state, nbrs, params, t_target):
        dtype = state.time.dtype
        tiny = 16 * jnp.finfo(dtype).eps * jnp.maximum(1.0, jnp.abs(t_target))
        zero = StepInfo(jnp.zeros((), dtype), jnp.zeros((), jnp.int32), jnp.zeros((), dtype),
                        jnp.zeros((), dtype), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
                        jnp.zeros((), jnp.int32), jnp.asarray(False), jnp.asarray(False),
                        jnp.asarray(False))

        def run(carry):
            (new, nl, code), info = step(carry, params, t_target)
            bad = (code & STOP) != 0
            kept = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b), carry[0], new)
            info = dataclasses.replace(info, taken=info.taken & ~bad,
                                       rejected=info.rejected & ~bad)
            return (kept, nl, code), info

        def body(carry, _):
            st, _, code = carry
            go = ((code & STOP) == 0) & (t_target - st.time > tiny)
            return lax.cond(go, run, lambda c: (c, zero), carry)

        (state, nbrs, code), infos = lax.scan(
            body, (state, nbrs, jnp.asarray(0, jnp.int32)), None, length=n_steps)
        return state, nbrs, code, infos

    return chunk


def count_pairs(idx: np.ndarray, position: np.ndarray, radius: float) -> int:
    """Largest number of neighbours inside `radius` of any particle (host, from a list)."""
    n = len(position)
    j = np.minimum(idx, n - 1)
    d2 = np.sum((position[:, None, :] - position[j]) ** 2, axis=-1)
    return int(np.max(np.sum((idx < n) & (d2 < radius * radius), axis=1)))


class Simulation:
    """Drives one scene: allocates tables, compiles chunks once per capacity, advances in time.

    Args:
      config: static `SceneConfig`.
      spec: `NeighborSpec` of the scene (box and cutoff).
      state: initial `ParticleState`.
      params: `Params` (may be replaced between calls to `advance`: no recompilation).
      chunk_steps: steps per scan chunk.
      pair_capacity_factor: head room of the 2h pair table over the initial maximum.
      solve: optional injected pressure solve (see `_pressure.make_cg_solve`).
      pair_capacity: start with this many 2h-pair slots (default: from the initial state).
      neighbor_capacity: start with this many neighbour-list slots (testing the recovery).

    `history` holds one entry per taken step for each `StepInfo` field (and "time", the end
    of the step): "rebuilt" counts the jax-md rebuilds (not the host reallocations after an
    overflow, listed in `reallocations`); a run resumed from a frame older than that field
    has -1 there for its earlier steps.
    """

    def __init__(self, config: SceneConfig, spec: nb.NeighborSpec, state: ParticleState,
                 params: Params, chunk_steps: int = 64, pair_capacity_factor: float = 1.3,
                 solve=None, pair_capacity: Optional[int] = None,
                 neighbor_capacity: Optional[int] = None):
        self.config, self.spec, self.params = config, spec, params
        nb.check_fluid_rows(spec, state)
        self.state = state
        self.chunk_steps = int(chunk_steps)
        self.solve = solve
        self.nbrs = nb.allocate(spec, state.position)
        if neighbor_capacity is not None and neighbor_capacity < self.nbrs.idx.shape[1]:
            # testing aid: start with too few slots; the first update rebuilds and overflows
            import dataclasses as _dc

            k = int(neighbor_capacity)
            self.nbrs = _dc.replace(self.nbrs, idx=self.nbrs.idx[:, :k], max_occupancy=k,
                                    reference_position=self.nbrs.reference_position + 1e3)
        if pair_capacity is None:
            h = float(params.h_over_dr) * config.dr
            n_max = count_pairs(np.asarray(self.nbrs.idx), np.asarray(state.position),
                                K.SUPPORT * h)
            pair_capacity = int(math.ceil(n_max * pair_capacity_factor)) + 2
        self.pair_capacity = min(int(pair_capacity), self.nbrs.idx.shape[1])
        # walls and dummies never move: their mutual pairs are found once
        self.solids = None
        if config.uses_static_solid_pairs:
            self.solids = nb.solid_pairs(spec, state, K.SUPPORT * float(params.h_over_dr)
                                         * config.dr, config.dr, idx=self.nbrs.idx,
                                         moving=config.moving_mask(state.n))
        self.trace_count = 0
        self.reallocations: list = []
        self.cg_failures = 0
        self.rejected = 0  # steps rejected and retried with half the Δt (adaptive rule)
        self.history: dict = {k: [] for k in ("time", "dt", "cg_iterations", "cg_residual",
                                               "v_max", "n_surface", "lost", "guarded",
                                               "rebuilt")}
        self.wall_time = 0.0
        self._compiled: dict = {}

    # -- compilation --------------------------------------------------------------------------
    def _key(self):
        return (self.nbrs.idx.shape[1], self.nbrs.cell_list_capacity, self.pair_capacity,
                None if self.solids is None else self.solids.capacities)

    def _chunk(self) -> Callable:
        key = self._key()
        if key not in self._compiled:
            step = make_step(self.config, self.spec, self.pair_capacity, solve=self.solve,
                             solids=self.solids)

            def counted(*args):
                self.trace_count += 1  # runs at trace time only
                return make_chunk(step, self.chunk_steps)(*args)

            self._compiled[key] = jax.jit(counted)
        return self._compiled[key]

    # -- recovery -----------------------------------------------------------------------------
    def _grow(self, code: int, state: ParticleState):
        if len(self.reallocations) >= nb.MAX_REALLOCATIONS * 4:
            raise SimulationError(code, int(state.step), float(state.time), state,
                                  "too many reallocations")
        before = self._key()
        # the list held at the chunk start is still valid when only the pair table overflowed
        if code & (Code.NEIGHBOR_OVERFLOW | Code.CELL_OVERFLOW):
            self.nbrs = nb.grown(self.spec, self.nbrs, state.position, code)
        if code & Code.PAIR_OVERFLOW:  # the fluid rows' table or the solid rows' one
            self.pair_capacity = int(math.ceil(self.pair_capacity * nb.GROWTH))
            if self.solids is not None:
                self.solids = self.solids.grown()
            if self.pair_capacity > self.nbrs.idx.shape[1]:
                self.nbrs = nb.allocate(self.spec, state.position,
                                        min_capacity=self.pair_capacity,
                                        min_cell_capacity=self.nbrs.cell_list_capacity)
        after = self._key()
        self.reallocations.append(dict(step=int(state.step), time=float(state.time),
                                       code=Code(code & int(RECOVERABLE)).name, before=before,
                                       after=after))
        warnings.warn(
            f"step {int(state.step)}, t = {float(state.time):.5g} s: {describe(code)}; "
            f"capacities (neighbours, cell, pairs) {before} -> {after}; rerunning from the last "
            "good state (recompiles once)", CapacityWarning, stacklevel=3)

    def rebuild_neighbors(self, min_capacity: int = 0, min_cell_capacity: int = 0) -> None:
        """Rebuild the neighbour list from the current positions, keeping at least the current
        (or the given) capacities. Frames do this so that a resumed run, which must build its
        list from the saved state, continues with exactly the list an uninterrupted run has."""
        self.nbrs = nb.allocate(self.spec, self.state.position,
                                min_capacity=max(min_capacity, self.nbrs.idx.shape[1]),
                                min_cell_capacity=max(min_cell_capacity,
                                                      self.nbrs.cell_list_capacity))

    @property
    def capacities(self) -> tuple:
        """(neighbour slots, cell capacity, pair slots, solid rows' fluid slots): the compiled
        chunk's table sizes."""
        return self._key()

    # -- time loop ----------------------------------------------------------------------------
    def advance(self, t_target: float, params: Optional[Params] = None,
                callback: Optional[Callable] = None) -> ParticleState:
        """Advance to exactly `t_target` (s). Returns the new state (also in `self.state`)."""
        if params is not None:
            self.params = params
        if not math.isfinite(t_target):
            raise ValueError(f"t_target must be finite, got {t_target!r}")
        state = self.state
        dtype = state.time.dtype
        tgt = jnp.asarray(t_target, dtype)
        tiny = 16 * float(jnp.finfo(dtype).eps) * max(1.0, abs(t_target))
        grows = 0
        while t_target - float(state.time) > tiny:
            t0 = _time.perf_counter()
            new, nbrs, code, infos = self._chunk()(state, self.nbrs, self.params, tgt)
            code = int(code)
            self.wall_time += _time.perf_counter() - t0
            taken = np.asarray(infos.taken)
            if taken.any():
                self._record(infos, taken)
            if not code & int(RECOVERABLE):  # a chunk that is rerun counts once, when rerun
                self.rejected += int(np.sum(np.asarray(infos.rejected)))
            # a step that overflowed a table also computed its other checks from an incomplete
            # table: recover first, and judge the step again once it has been rerun
            if code & int(FATAL) and not code & int(RECOVERABLE):
                self.state = new
                raise SimulationError(code & int(FATAL), int(new.step), float(new.time), new)
            if code & Code.CG_NOT_CONVERGED:
                self.cg_failures += 1
                warnings.warn(f"before t = {float(new.time):.5g} s: "
                              f"{describe(Code.CG_NOT_CONVERGED)}", ConvergenceWarning,
                              stacklevel=2)
            if code & Code.LOST_PARTICLES and not code & int(RECOVERABLE):
                warnings.warn(f"before t = {float(new.time):.5g} s: {self.lost} fluid particles "
                              f"lost so far; {describe(Code.LOST_PARTICLES)}", LostWarning,
                              stacklevel=2)
            state = new
            if code & int(RECOVERABLE):
                grows += 1
                if grows > nb.MAX_REALLOCATIONS:
                    raise SimulationError(code, int(state.step), float(state.time), state,
                                          f"still overflowing after {grows - 1} reallocations")
                self._grow(code, state)
                continue
            grows = 0
            self.nbrs = nbrs
            self.state = state
            if callback is not None:
                callback(self)
        self.state = state
        return state

    def _record(self, infos: StepInfo, taken):
        dt = np.asarray(infos.dt)[taken]
        t_end = float(self.state.time) if not self.history["time"] else self.history["time"][-1]
        # times at the end of each taken step
        self.history["time"].extend((t_end + np.cumsum(dt)).tolist())
        self.history["dt"].extend(dt.tolist())
        for k in ("cg_iterations", "cg_residual", "v_max", "n_surface", "lost", "guarded",
                  "rebuilt"):
            self.history[k].extend(np.asarray(getattr(infos, k))[taken].tolist())
        g = int(np.sum(np.asarray(infos.guarded)[taken]))
        if g:
            warnings.warn(f"before t = {float(self.history['time'][-1]):.5g} s: {g} fluid "
                          "particle position(s) were put back above the bed or inside an end "
                          "wall (SceneConfig.bed_guard)", GuardWarning, stacklevel=3)

    @property
    def lost(self) -> int:
        """Fluid particles removed because they left the search box (wall leaks, splashes)."""
        return int(sum(self.history["lost"]))

    @property
    def steps(self) -> int:
        return int(self.state.step)
