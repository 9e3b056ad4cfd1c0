"""Batched ensembles: many parameter sets of one scene in one compiled program.

`simulate_batch(scene, params_batch, t_end)` runs B members of one scene (same particles, same
static `SceneConfig`), each with its own `Params`, its own state and its own neighbour list
(positions diverge), as ``jax.vmap`` of the scan chunk of `_simulate.make_chunk` over
``(state, nbrs, params, t_target)``. All members share one compilation; a new batch of the same
size and capacities never recompiles.

When more than one device is given (or available), the member axis is sharded over a
one-dimensional `jax.sharding.Mesh` with axis name ``"batch"``: the inputs are placed with
``NamedSharding(mesh, PartitionSpec("batch"))`` and the vmapped chunk runs under
``jax.shard_map`` over that axis, so each device advances its own members with no
communication at all (not even for the CG loop condition, which under a plain ``jit`` of the
vmapped chunk would be an all-reduce per iteration). The batch is padded to a multiple of the
device count with frozen copies of member 0; the padding is dropped from the result.

Host work happens only between chunks, as in `Simulation`:

* a member whose step raised a fatal code (NONFINITE, STEP_TOO_LARGE, LEFT_DOMAIN, BLOW_UP)
  keeps its last good state and is frozen (its target time is set to its own time, so its
  later steps are no-ops); the others go on. Its `SimulationError` is kept in
  ``result.errors[i]`` (``stop_on_error=True`` raises it instead);
* an overflow of a neighbour, cell or pair table in any member grows the shared capacities
  by `_neighbors.GROWTH` (warning `CapacityWarning`) and every member continues from the
  state the chunk handed back, which is its last good state: for the member that overflowed
  the state before the failing step (so no result ever comes from an overflowed table), for
  the others the end of their chunk. This is what `Simulation` does; it recompiles once.

Cost model under ``vmap``: a batched ``lax.cond`` evaluates both branches and selects, so
steps after a member reached its target are computed and discarded, and each CG solve runs as
many iterations as the slowest member of the batch needs (the CG loop condition is an "any"
over the members). jax-md's "rebuild only past half the skin" test would also become a select
and rebuild every list at every step; `_driver.synced_update` keeps it a real cond by letting the
members agree on when to rebuild. Measured on the 2-core CPU (benchmarks/ensemble.py,
benchmarks/results/ensemble.json): an ensemble costs 1.3-1.8x the CPU time per member-step of
sequential runs (batched gathers and a working set B times larger), so on a CPU it is a
convenience (one compile, one call, sharding), not a speed-up. The gain it is built for is on
devices that one small scene cannot fill (GPUs: not measured yet, benchmarks/gpu_check.py
measures it) and on several devices (the batch axis shards with no communication).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time as _time
import warnings
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import _neighbors as nb
from ._results import FATAL, RECOVERABLE, Code, SimulationError, describe
from ._driver import (CapacityWarning, ConvergenceWarning, LostWarning, MemberAxis, Tables,
                      make_chunk, pad_members, regrow, size_tables, stack_lists, tree_take)
from ._layout import SceneBatch, stack_scenes
from ._state import tree_stack
from ._state import (PARAM_FIELDS, Kind, ParticleState, Params, batch_size,  # noqa: F401
                     stack_params, unstack_params)
from ._step import make_step

HISTORY_KEYS = ("time", "dt", "cg_iterations", "cg_residual", "v_max", "n_surface", "lost",
                "guarded", "rebuilt")


class MemberStoppedWarning(UserWarning):
    """An ensemble member stopped on a fatal code; the other members go on."""


# -- building batches -----------------------------------------------------------------------
def params_grid(base: Params, **axes) -> Params:
    """Cartesian product of parameter values around `base`, stacked as a batch.

    ``params_grid(scene.params, beta=np.linspace(0.90, 0.98, 9), mu=[1e-3, 2e-3])`` gives 18
    members, ordered as ``itertools.product(beta, mu)`` (the last axis varies fastest); see
    `grid_points` for the values of each member. Every member is validated by `Params.create`.
    """
    unknown = sorted(set(axes) - set(PARAM_FIELDS))
    if unknown:
        raise ValueError(f"unknown Params fields {unknown}; known: {', '.join(PARAM_FIELDS)}")
    if not axes:
        raise ValueError("params_grid needs at least one axis, e.g. beta=[0.9, 0.94]")
    dtype = base.beta.dtype
    fixed = {f: float(getattr(base, f)) for f in PARAM_FIELDS}
    members = [Params.create(**{**fixed, **pt}, dtype=dtype) for pt in grid_points(**axes)]
    return stack_params(members, dtype)


def grid_points(**axes) -> list:
    """The members of `params_grid(base, **axes)` as dicts, in the same order."""
    names = list(axes)
    values = [np.atleast_1d(np.asarray(v, dtype=float)).tolist() for v in axes.values()]
    return [dict(zip(names, combo)) for combo in itertools.product(*values)]


def process_slice(batch: Params, process_index: Optional[int] = None,
                  process_count: Optional[int] = None):
    """The members this process runs in a multi-host ensemble: ``(local_batch, indices)``.

    Members are dealt round-robin (member i goes to process i mod process_count), so a grid
    sorted by cost spreads evenly. Defaults: ``jax.process_index()`` / ``jax.process_count()``
    (call ``jax.distributed.initialize()`` first). Each process then runs
    ``simulate_batch(scene, local_batch, t_end, devices=jax.local_devices())``: no array spans
    hosts, so nothing is communicated between hosts during the run (docs/scaling.md).
    """
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    n = batch_size(batch)
    idx = np.arange(pi, n, pc)
    if len(idx) == 0:
        raise ValueError(f"process {pi} of {pc} has no member of a batch of {n}")
    return jax.tree_util.tree_map(lambda a: a[idx], batch), idx


# -- the result -----------------------------------------------------------------------------
@dataclasses.dataclass
class EnsembleResult:
    """Outcome of `simulate_batch`.

    Attributes:
      states: final `ParticleState` of every member, leaves batched ``[B, ...]`` (the last good
        state for a member that stopped).
      params: the `Params` batch that was run (``[B]`` leaves).
      codes: ``[B]`` OR of the reported (non-recoverable) `Code` bits of each member.
      errors: per member the `SimulationError` that stopped it, or None.
      history: per member a dict of lists like `Simulation.history` (time, dt, cg_iterations,
        cg_residual, v_max, n_surface, lost), one entry per step taken.
      wall_time: seconds spent in `advance` (host loop included, compilation included).
      trace_count: times the batched chunk was traced (1 unless a capacity grew).
      reallocations: capacity growths (step range, code, before/after capacities, members).
      devices: the devices the batch was sharded over (one entry when not sharded).
      member_devices: per member the device that holds its state (read from the sharded
        arrays' ``addressable_shards``).
      cg_failures: ``[B]`` chunks in which a member's pressure solve hit its limit.
    """

    states: ParticleState
    params: Params
    codes: np.ndarray
    errors: list
    history: list
    wall_time: float
    trace_count: int
    reallocations: list
    devices: list
    member_devices: list
    cg_failures: np.ndarray

    @property
    def n(self) -> int:
        return len(self.errors)

    @property
    def ok(self) -> np.ndarray:
        """``[B]`` True where the member reached the target time without a fatal code."""
        return np.array([e is None for e in self.errors])

    def member(self, i: int) -> ParticleState:
        """The final state of member i (unbatched)."""
        return jax.tree_util.tree_map(lambda a: a[i], self.states)

    def steps(self) -> np.ndarray:
        return np.asarray(self.states.step)

    def summary(self) -> str:
        """One line per member: OK with its step count, or why it stopped."""
        lines = []
        for i, e in enumerate(self.errors):
            if e is None:
                extra = f"; reported {Code(int(self.codes[i])).name}" if self.codes[i] else ""
                lines.append(f"member {i}: OK, {int(self.states.step[i])} steps, "
                             f"t = {float(self.states.time[i]):.6g} s{extra}")
            else:
                lines.append(str(e))
        return "\n".join(lines)

    def raise_for_errors(self):
        """Raise the first member's `SimulationError`, if any member stopped."""
        for e in self.errors:
            if e is not None:
                raise e


# -- the driver -----------------------------------------------------------------------------
def _describe_member(params: Params, i: int, varying: Sequence[str]) -> str:
    vals = ", ".join(f"{f} = {float(getattr(params, f)[i]):.6g}" for f in varying)
    return f"member {i}" + (f" ({vals})" if vals else "")


class Ensemble:
    """Drives B members of one scene as one vmapped (and optionally sharded) program.

    Args:
      scene: a `Scene` (its config, spec and initial state are shared by all members).
      params_batch: a `Params` batch (leaves ``[B]``, see `stack_params`, `params_grid`) or a
        list of `Params`.
      chunk_steps: steps per scan chunk.
      devices: devices to shard the member axis over; default: all of
        ``jax.local_devices()`` when there are several, else none (plain ``jit(vmap)``).
      states: optional batched initial states (leaves ``[B, ...]``, same particle count), e.g.
        members whose initial state depends on their Params; default: the scene's state.
      stop_on_error: raise a member's `SimulationError` as soon as it stops (default: report
        it in the result and go on with the others).
      sync_rebuild: rebuild all members' neighbour lists together when any member needs it
        (default; see `_driver.synced_update`); False keeps jax-md's own per-list decision,
        which under vmap rebuilds every list at every step (bit-for-bit the single-run lists,
        much slower).
      pair_capacity_factor, solve, pair_capacity: as in `Simulation`.
    """

    def __init__(self, scene, params_batch, *, chunk_steps: int = 64,
                 devices: Optional[Sequence] = None, states: Optional[ParticleState] = None,
                 stop_on_error: bool = False, sync_rebuild: bool = True,
                 pair_capacity_factor: float = 1.3, solve=None,
                 pair_capacity: Optional[int] = None):
        self.config, self.spec = scene.config, scene.spec
        dtype = self.config.jdtype
        if isinstance(params_batch, Params) and np.ndim(params_batch.beta) == 0:
            params_batch = [params_batch]
        if not isinstance(params_batch, Params):
            params_batch = stack_params(params_batch, dtype)
        params_batch = params_batch.astype(dtype)
        self.n = batch_size(params_batch)
        self.params = params_batch
        self.varying = [f for f in PARAM_FIELDS
                        if np.ptp(np.asarray(getattr(params_batch, f))) > 0]
        self._check_params(scene)
        self.chunk_steps = int(chunk_steps)
        self.solve = solve
        self.stop_on_error = bool(stop_on_error)
        self.sync_rebuild = bool(sync_rebuild)

        self.axis = MemberAxis(self.n, devices)
        self.devices = self.axis.devices
        if self.devices is not None:
            mine = set(jax.local_devices())
            foreign = [d for d in self.devices if d not in mine]
            if foreign:
                raise ValueError(
                    f"devices {foreign[:4]} belong to other processes; a multi-host ensemble "
                    "runs one slice of the batch per process on its local devices: "
                    "local, idx = process_slice(batch); simulate_batch(scene, local, t, "
                    "devices=jax.local_devices()) (docs/scaling.md)")
        self.n_padded = self.axis.n_padded
        pad = self.axis.pad

        if states is None:
            states = tree_stack([scene.state] * self.n)
        if int(np.shape(states.time)[0]) != self.n:
            raise ValueError(f"states has {np.shape(states.time)[0]} members, params {self.n}")
        nb.check_fluid_rows(self.spec, states)
        self._state = self._pad(states, pad)
        self._params = self._pad(params_batch, pad)
        self.stopped = np.zeros(self.n_padded, bool)
        self.stopped[self.n:] = True  # padding members never step
        self.errors: list = [None] * self.n
        self.codes = np.zeros(self.n, np.int64)
        self.cg_failures = np.zeros(self.n, np.int64)
        self.history = [{k: [] for k in HISTORY_KEYS} for _ in range(self.n)]
        self.reallocations: list = []
        self.trace_count = 0
        self.wall_time = 0.0
        self._compiled: dict = {}

        pos = np.asarray(self._state.position)
        member0 = tree_take(states, 0)
        tables = size_tables(self.spec, self.config, pos,
                             np.asarray(self._params.h_over_dr), live=self._live(),
                             pair_factor=pair_capacity_factor, pair_capacity=pair_capacity,
                             solid_state=member0 if self._shared_walls(states) else None)
        self.capacities, self.solids = tables.capacities, tables.solids
        self._nbrs = self._stack(tables.lists)
        self.mesh, self.sharding = self.axis.mesh, self.axis.sharding
        self._place()
        self._initial = (self._state, self._nbrs, self.capacities, self.solids,
                         self.stopped.copy())

    def reset(self):
        """Back to the initial states, keeping what was compiled (for repeated timings or a
        new sweep from t = 0): the next `advance` reuses the compiled chunk."""
        self._state, self._nbrs, self.capacities, self.solids, stopped = self._initial
        self.stopped = stopped.copy()
        self.errors = [None] * self.n
        self.codes[:] = 0
        self.cg_failures[:] = 0
        self.history = [{k: [] for k in HISTORY_KEYS} for _ in range(self.n)]
        self.reallocations = []
        self.wall_time = 0.0

    # -- set-up helpers -----------------------------------------------------------------------
    def _check_params(self, scene):
        h_scene = float(scene.params.h_over_dr)
        for i in range(self.n):
            h = float(self.params.h_over_dr[i])
            if h > h_scene * (1 + 1e-12):
                raise ValueError(
                    f"{_describe_member(self.params, i, ['h_over_dr'])}: h/dr exceeds the "
                    f"scene's {h_scene:g}, for which its neighbour-list cutoff was built; "
                    "build the scene with the largest h/dr of the batch")
        for f in PARAM_FIELDS:
            v = np.asarray(getattr(self.params, f))
            if not np.all(np.isfinite(v)):
                raise ValueError(f"Params.{f} of members {np.flatnonzero(~np.isfinite(v))} "
                                 "is not finite")

    @staticmethod
    def _pad(tree, pad):
        return pad_members(tree, pad)

    def _live(self) -> list:
        return [i for i in range(self.n_padded) if not self.stopped[i]] or [0]

    def _stack(self, lists):
        return stack_lists(lists, int(self._state.position.shape[1]),
                           self.spec.skin if self.sync_rebuild else None)

    def _place(self):
        self._state, self._nbrs, self._params = self.axis.place(self._state, self._nbrs,
                                                                self._params)

    def _shared_walls(self, states) -> bool:
        """Whether the members share their walls (then their static solid-solid pairs,
        `_neighbors.SolidPairs`, are found once for all)."""
        x, kind = np.asarray(states.position), np.asarray(states.kind)
        solid = kind[0] != int(Kind.FLUID)
        return bool(np.all(kind == kind[0]) and np.all(x[:, solid] == x[0, solid]))

    @property
    def pair_capacity(self) -> int:
        return self.capacities.pairs

    # -- compilation --------------------------------------------------------------------------
    def _key(self):
        return self.capacities.key

    def _chunk(self):
        key = self._key()
        if key not in self._compiled:
            step = make_step(self.config, self.spec, self.pair_capacity, solve=self.solve,
                             solids=self.solids)
            chunk = make_chunk(step, self.chunk_steps)

            def counted(state, nbrs, params, t_target):
                self.trace_count += 1  # runs at trace time only
                return chunk(state, nbrs, params, t_target)

            self._compiled[key] = self.axis.map(counted)
        return self._compiled[key]

    # -- recovery -----------------------------------------------------------------------------
    def _grow(self, codes, members, state, nbrs):
        if len(self.reallocations) >= nb.MAX_REALLOCATIONS * 4:
            for i in members:
                self._stop(int(i), int(codes[i]), state, "too many reallocations")
            return
        code = int(np.bitwise_or.reduce(codes[members])) & int(RECOVERABLE)
        before = self._key()
        grown = regrow(self.spec, Tables(None, self.capacities, self.solids), code,
                       np.asarray(state.position), live=self._live())
        self.capacities, self.solids = grown.capacities, grown.solids
        # only the pair table grew: every member's list is still valid at its state
        self._nbrs = nbrs if grown.lists is None else self._stack(grown.lists)
        after = self._key()
        steps = np.asarray(state.step)[members]
        self.reallocations.append(dict(members=[int(i) for i in members],
                                       steps=[int(s) for s in steps],
                                       code=Code(code).name, before=before, after=after))
        warnings.warn(
            f"members {list(map(int, members))} (steps {list(map(int, steps))}): "
            f"{describe(code)}; capacities (neighbours, cell, pairs) {before} -> {after}; every "
            "member continues from its last good state (recompiles once)", CapacityWarning,
            stacklevel=3)

    # -- time loop ----------------------------------------------------------------------------
    def advance(self, t_target: float) -> EnsembleResult:
        """Advance every live member to exactly `t_target` (s)."""
        if not math.isfinite(t_target):
            raise ValueError(f"t_target must be finite, got {t_target!r}")
        t_start = _time.perf_counter()
        dtype = self.config.jdtype
        tiny = 16 * float(jnp.finfo(dtype).eps) * max(1.0, abs(t_target))
        grows = 0
        try:
            while True:
                times = np.asarray(self._state.time, dtype=np.float64)
                live = (~self.stopped) & (t_target - times > tiny)
                if not live.any():
                    break
                # frozen members get their own time as target: all their steps are no-ops
                tt = jnp.asarray(np.where(live, t_target, times), dtype)
                if self.sharding is not None:
                    tt = jax.device_put(tt, self.sharding)
                new, nbrs, codes, infos = self._chunk()(self._state, self._nbrs, self._params,
                                                        tt)
                codes = np.asarray(codes).astype(np.int64)
                codes[~live] = 0
                cg_bad, lost = self._record(infos, times)
                rec = (codes & int(RECOVERABLE)) != 0
                # a member that overflowed also judged its step from an incomplete table:
                # recover first and judge the step again once it has been rerun
                fatal = ((codes & int(FATAL)) != 0) & ~rec
                self._state = new
                self._report(codes, fatal, rec, new, cg_bad, lost)
                if rec.any():
                    grows += 1
                    members = np.flatnonzero(rec)
                    if grows > nb.MAX_REALLOCATIONS:
                        for i in members:
                            self._stop(int(i), int(codes[i]), new,
                                       f"still overflowing after {grows - 1} reallocations")
                        grows = 0
                        self._nbrs = nbrs
                        continue
                    self._grow(codes, members, new, nbrs)
                    self._place()
                    continue
                grows = 0
                self._nbrs = nbrs
        finally:
            self.wall_time += _time.perf_counter() - t_start
        return self.result()

    def _record(self, infos, t0):
        """Append the taken steps to each member's history; return per member whether a taken
        step's solve missed its tolerance and how many particles taken steps lost (a step that
        overflowed a table is not taken: it is rerun, and its CG result does not count)."""
        taken = np.asarray(infos.taken)
        cg_bad = np.zeros(self.n_padded, bool)
        lost = np.zeros(self.n_padded, np.int64)
        if not taken.any():
            return cg_bad, lost
        fields = {k: np.asarray(getattr(infos, k)) for k in HISTORY_KEYS if k != "time"}
        rtol = float(self.config.cg_rtol)
        cg_bad = np.any(taken & (fields["cg_residual"] > rtol * 1.0001 + 1e-30), axis=1)
        lost = np.sum(np.where(taken, fields["lost"], 0), axis=1)
        for i in range(self.n):
            tk = taken[i]
            if not tk.any():
                continue
            dt = fields["dt"][i][tk]
            h = self.history[i]
            h["time"].extend((t0[i] + np.cumsum(dt)).tolist())
            for k, v in fields.items():
                h[k].extend(v[i][tk].tolist())
        return cg_bad, lost

    def _report(self, codes, fatal, rec, new, cg_bad, lost):
        for i in range(self.n):
            c = int(codes[i])
            if not c:
                continue
            who = _describe_member(self.params, i, self.varying)
            if cg_bad[i]:
                self.codes[i] |= int(Code.CG_NOT_CONVERGED)
                self.cg_failures[i] += 1
                warnings.warn(f"{who}, before t = {float(new.time[i]):.5g} s: "
                              f"{describe(Code.CG_NOT_CONVERGED)}", ConvergenceWarning,
                              stacklevel=3)
            if lost[i]:
                self.codes[i] |= int(Code.LOST_PARTICLES)
                total = int(sum(self.history[i]["lost"]))
                warnings.warn(f"{who}, before t = {float(new.time[i]):.5g} s: {total} fluid "
                              f"particles lost so far; {describe(Code.LOST_PARTICLES)}",
                              LostWarning, stacklevel=3)
            if fatal[i]:
                self._stop(i, c & int(FATAL), new)

    def _stop(self, i, code, new, detail=""):
        who = _describe_member(self.params, i, self.varying)
        state = tree_take(new, i)
        err = SimulationError(code, int(state.step), float(state.time), state,
                              "; ".join(x for x in (who, detail) if x))
        self.errors[i] = err
        self.stopped[i] = True
        self.codes[i] |= code
        if self.stop_on_error:
            raise err
        warnings.warn(f"{err}; the other members go on", MemberStoppedWarning, stacklevel=4)

    # -- output -------------------------------------------------------------------------------
    @property
    def device_state(self) -> ParticleState:
        """The batched state as it lives on the devices (padding included, sharded)."""
        return self._state

    def member_devices(self) -> list:
        """Per member the device holding its state (from the sharded position array)."""
        x = self._state.position
        if self.sharding is None:
            dev = next(iter(x.devices()))
            return [str(dev)] * self.n
        out = [None] * self.n_padded
        for sh in x.addressable_shards:
            rows = range(self.n_padded)[sh.index[0]]
            for r in rows:
                out[r] = str(sh.device)
        return out[:self.n]

    def result(self) -> EnsembleResult:
        n = self.n
        states = jax.tree_util.tree_map(lambda a: a[:n], self._state)
        devices = [str(d) for d in (self.devices or [next(iter(self._state.time.devices()))])]
        return EnsembleResult(
            states=states, params=self.params, codes=self.codes.copy(),
            errors=list(self.errors), history=self.history, wall_time=self.wall_time,
            trace_count=self.trace_count, reallocations=list(self.reallocations),
            devices=devices, member_devices=self.member_devices(),
            cg_failures=self.cg_failures.copy())


def simulate_batch(scene, params_batch=None, t_end: float = None, *, chunk_steps: int = 64,
                   devices: Optional[Sequence] = None, states: Optional[ParticleState] = None,
                   stop_on_error: bool = False, sync_rebuild: bool = True,
                   pair_capacity_factor: float = 1.3, solve=None) -> EnsembleResult:
    """Run every member of `params_batch` on `scene` to `t_end` (s), one compile for all.

    Args:
      scene: a `Scene` (`column_collapse`, `still_tank`, a case), or several experiments: a
        list of scenes sharing one `SceneConfig`, or a `SceneBatch` (`stack_scenes`); then
        member i is experiment i, in the padded layout (``batch.member(i, result.states)``
        gives its own particles).
      params_batch: `Params` with ``[B]`` leaves (`stack_params`, `params_grid`) or a list;
        for several experiments None (default there) runs each with its scene's params.
      t_end: target time, shared by all members.
      chunk_steps: steps per scan chunk (host checks happen between chunks).
      devices: shard the member axis over these devices (default: all local devices when
        there are several); the batch is padded to a multiple of their count.
      states: batched initial states (default: the scene's state for every member).
      stop_on_error: raise the first member's `SimulationError` instead of reporting it.

    Returns:
      `EnsembleResult`: final states ``[B, ...]``, per-member history, codes and errors.
    """
    if t_end is None:
        raise ValueError("simulate_batch needs t_end (s)")
    if isinstance(scene, (list, tuple)) or hasattr(scene, "scenes"):
        # several experiments: one padded layout (`_layout.stack_scenes`)
        batch = scene if isinstance(scene, SceneBatch) else stack_scenes(scene)
        if states is not None:
            raise ValueError("simulate_batch over several experiments takes the states of "
                             "their scenes; do not pass states")
        params_batch = batch.params if params_batch is None else params_batch
        if not isinstance(params_batch, Params):
            params_batch = stack_params(params_batch, batch.config.jdtype)
        if batch_size(params_batch) != batch.n:
            raise ValueError(f"{batch_size(params_batch)} parameter sets for {batch.n} "
                             "experiments")
        states = batch.state
        scene = dataclasses.replace(batch.scenes[0], spec=batch.spec,
                                    state=tree_take(batch.state, 0))
    elif params_batch is None:
        raise ValueError("simulate_batch of one scene needs params_batch (a Params batch or a "
                         "list of Params)")
    ens = Ensemble(scene, params_batch, chunk_steps=chunk_steps, devices=devices,
                   states=states, stop_on_error=stop_on_error, sync_rebuild=sync_rebuild,
                   pair_capacity_factor=pair_capacity_factor, solve=solve)
    return ens.advance(t_end)
