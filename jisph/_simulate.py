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

from . import _neighbors as nb
from ._driver import (CapacityWarning, ConvergenceWarning, GuardWarning, LostWarning,
                      Tables, make_chunk, regrow, size_tables)
from ._results import FATAL, RECOVERABLE, Code, SimulationError, describe
from ._state import ParticleState, Params
from ._step import SceneConfig, StepInfo, make_step

__all__ = ["Simulation", "CapacityWarning", "ConvergenceWarning", "GuardWarning", "LostWarning"]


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
        self.tables = size_tables(spec, config, np.asarray(state.position)[None],
                                  [float(params.h_over_dr)], pair_factor=pair_capacity_factor,
                                  pair_capacity=pair_capacity, solid_state=state)
        if neighbor_capacity is not None and neighbor_capacity < self.nbrs.idx.shape[1]:
            # testing aid: start with too few slots; the first update rebuilds and overflows
            k = int(neighbor_capacity)
            short = dataclasses.replace(self.nbrs, idx=self.nbrs.idx[:, :k], max_occupancy=k,
                                        reference_position=self.nbrs.reference_position + 1e3)
            self.tables = Tables([short], dataclasses.replace(
                self.tables.capacities, neighbours=k,
                pairs=min(self.tables.capacities.pairs, k)), self.tables.solids)
        self.trace_count = 0
        self.reallocations: list = []
        self.cg_failures = 0
        self.rejected = 0  # steps rejected and retried with half the Δt (adaptive rule)
        self.history: dict = {k: [] for k in ("time", "dt", "cg_iterations", "cg_residual",
                                               "v_max", "n_surface", "lost", "guarded",
                                               "rebuilt")}
        self.wall_time = 0.0
        self._compiled: dict = {}

    @classmethod
    def from_scene(cls, scene, **kwargs) -> "Simulation":
        """The simulation of a `Scene` (its config, spec, initial state and params); `kwargs`
        as the constructor's (chunk_steps, solve, capacities)."""
        return cls(scene.config, scene.spec, scene.state, scene.params, **kwargs)

    # -- tables -------------------------------------------------------------------------------
    @property
    def nbrs(self):
        """The jax-md neighbour list the next chunk starts from."""
        return self.tables.lists[0]

    @nbrs.setter
    def nbrs(self, value):
        caps = dataclasses.replace(self.tables.capacities, neighbours=int(value.idx.shape[1]),
                                   cells=int(value.cell_list_capacity))
        self.tables = Tables([value], caps, self.tables.solids)

    @property
    def pair_capacity(self) -> int:
        return self.tables.capacities.pairs

    @pair_capacity.setter
    def pair_capacity(self, value: int):  # a resumed run restores its capacities
        caps = dataclasses.replace(self.tables.capacities, pairs=int(value))
        self.tables = Tables(self.tables.lists, caps, self.tables.solids)

    @property
    def solids(self):
        return self.tables.solids

    @solids.setter
    def solids(self, value):
        caps = dataclasses.replace(self.tables.capacities,
                                   solids=None if value is None else value.capacities)
        self.tables = Tables(self.tables.lists, caps, value)

    # -- compilation --------------------------------------------------------------------------
    def _key(self):
        return self.tables.capacities.key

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
        self.tables = regrow(self.spec, self.tables, code, np.asarray(state.position)[None])
        after = self._key()
        self.reallocations.append(dict(step=int(state.step), time=float(state.time),
                                       code=Code(code & int(RECOVERABLE)).name, before=before,
                                       after=after))
        warnings.warn(
            f"step {int(state.step)}, t = {float(state.time):.5g} s: {describe(code)}; "
            f"capacities (neighbours, cell, pairs) {before} -> {after}; rerunning from the last "
            "good state (recompiles once)", CapacityWarning, stacklevel=3)

    def restore_neighbors(self, idx, reference_position, cell_capacity: int) -> None:
        """Continue with a saved neighbour list (a frame's: what an uninterrupted run holds
        there): one allocated at the current positions, given the saved slots ``idx[N, K]``,
        reference positions and cell capacity, so the next chunk is the one the uninterrupted
        run compiled and the list is bit for bit its list."""
        idx = np.asarray(idx)
        base = nb.allocate(self.spec, self.state.position, min_capacity=idx.shape[1],
                           min_cell_capacity=int(cell_capacity))
        self.nbrs = dataclasses.replace(
            base, idx=jnp.asarray(idx, base.idx.dtype),
            reference_position=jnp.asarray(reference_position, base.reference_position.dtype),
            max_occupancy=int(idx.shape[1]), cell_list_capacity=int(cell_capacity))

    def rebuild_neighbors(self, min_capacity: int = 0, min_cell_capacity: int = 0) -> None:
        """Rebuild the neighbour list from the current positions, keeping at least the current
        (or the given) capacities (a resume from a frame that holds no list)."""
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
