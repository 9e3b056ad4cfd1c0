"""The driver core that every time loop uses (`Simulation`, `Ensemble`, `Rollout`,
`BatchRollout`): table capacities with one growth policy, the scan chunk, and the member-axis
batching (padding, vmap, shard_map).

Capacities. A compiled step has four static table sizes (`Capacities`): neighbour-list slots
per particle, the cell list's capacity, the 2h pair table's slots, and the solid rows' fluid
slots (`_neighbors.SolidPairs`). `size_tables` allocates the lists of one or several members and
sizes the pair table from the most pairs any member has now, times a head room. On an overflow
`Capacities.grown` grows what overflowed by `_neighbors.GROWTH` (the pair table also widens the
list if it no longer fits in it); `Capacities.key` is the compile key. The drivers that run
between chunks (`Simulation`, `Ensemble`) grow and rerun; the rollouts, which cannot stop
inside a differentiated scan, allocate with head room and raise on an overflow.

Chunk. `make_chunk` scans a step towards a target time; a step that raised a stop bit hands
back the state it started from, and the steps after it or after the target are no-ops.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _kernels as K
from . import _neighbors as nb
from ._results import FATAL, RECOVERABLE, Code
from ._state import tree_stack
from ._step import StepInfo

STOP = int(RECOVERABLE | FATAL)
MEMBERS = "members"  # vmap axis name of the member axis (inside a shard, the local members)
BATCH = "batch"  # mesh axis name of the sharded member axis


class CapacityWarning(UserWarning):
    """A neighbour/cell/pair table overflowed and was grown; the affected steps were rerun."""


class ConvergenceWarning(UserWarning):
    """A pressure solve stopped at its iteration limit."""


class GuardWarning(UserWarning):
    """Fluid particles crossed the bed surface or an end-wall face and were put back."""


class LostWarning(UserWarning):
    """Fluid particles left the domain box and were removed (and counted)."""


# -- capacities --------------------------------------------------------------------------------

def count_pairs(idx: np.ndarray, position: np.ndarray, radius: float) -> int:
    """Largest number of neighbours inside `radius` of any particle (host, from a list)."""
    n = len(position)
    j = np.minimum(idx, n - 1)
    d2 = np.sum((position[:, None, :] - position[j]) ** 2, axis=-1)
    return int(np.max(np.sum((idx < n) & (d2 < radius * radius), axis=1)))


@dataclasses.dataclass(frozen=True)
class Capacities:
    """The static table sizes of a compiled step.

    neighbours: neighbour-list slots per particle; cells: the cell list's capacity; pairs: the
    2h pair table's slots (at most `neighbours`); solids: the solid rows' fluid slots per
    block (`_neighbors.SolidPairs.capacities`), None without static solid pairs.
    """

    neighbours: int
    cells: int
    pairs: int
    solids: Optional[tuple] = None

    @property
    def key(self) -> tuple:
        """The compile key: one compiled chunk per distinct key."""
        return (self.neighbours, self.cells, self.pairs, self.solids)

    def grown(self, code: int) -> "Capacities":
        """The one growth policy: what overflowed in `code` grows by `_neighbors.GROWTH`; a
        pair table wider than the list widens the list."""
        k, cells, pairs, solids = self.key
        if code & Code.NEIGHBOR_OVERFLOW:
            k = int(math.ceil(k * nb.GROWTH))
        if code & Code.CELL_OVERFLOW:
            cells = int(math.ceil(cells * nb.GROWTH))
        if code & Code.PAIR_OVERFLOW:
            pairs = int(math.ceil(pairs * nb.GROWTH))
            if solids is not None:
                solids = tuple(int(math.ceil(c * nb.GROWTH)) for c in solids)
            k = max(k, pairs)
        return Capacities(k, cells, pairs, solids)

    def lists_change(self, other: "Capacities") -> bool:
        """Whether going from `self` to `other` needs new neighbour lists."""
        return (self.neighbours, self.cells) != (other.neighbours, other.cells)


@dataclasses.dataclass
class Tables:
    """The host-side tables of a run: one jax-md list per member (`lists`), the capacities,
    and the static solid-solid pairs (shared by the members; None where there are none)."""

    lists: list
    capacities: Capacities
    solids: Optional[nb.SolidPairs] = None


def allocate_lists(spec, positions, live=None, min_capacity: int = 0,
                   min_cell_capacity: int = 0) -> list:
    """One jax-md list per member of ``positions[B, N, 2]`` (host). Only the members in `live`
    (default all) are allocated; the others (stopped, padding) never use their list and get
    the first live member's."""
    live = list(range(len(positions))) if live is None else (list(live) or [0])
    lists = {i: nb.allocate(spec, jnp.asarray(positions[i]), min_capacity=min_capacity,
                            min_cell_capacity=min_cell_capacity) for i in live}
    return [lists.get(i, lists[live[0]]) for i in range(len(positions))]


def size_tables(spec, config, positions, h_over_dr, *, live=None, pair_factor: float = 1.3,
                headroom: float = 1.0, pair_capacity: Optional[int] = None,
                solid_state=None) -> Tables:
    """Allocate the members' lists and size the pair table (host).

    positions: ``[B, N, 2]``; h_over_dr: ``[B]`` (the support of each member). `headroom` > 1
    allocates the lists that much wider than they need now (and their cells): the rollouts,
    which never grow. The pair table holds ceil(most pairs × `pair_factor`) + 2 slots (or
    `pair_capacity`), at most the list's width. `solid_state`: a member state whose static
    solid pairs all members share (None: no solid pairs).
    """
    positions = np.asarray(positions)
    live_ids = list(range(len(positions))) if live is None else (list(live) or [0])
    lists = allocate_lists(spec, positions, live_ids)
    if headroom != 1.0:
        k0 = max(int(lists[i].idx.shape[1]) for i in live_ids)
        c0 = max(int(lists[i].cell_list_capacity) for i in live_ids)
        lists = allocate_lists(spec, positions, live_ids,
                               min_capacity=int(math.ceil(k0 * headroom)),
                               min_cell_capacity=int(math.ceil(c0 * headroom)))
    h = np.asarray(h_over_dr, float).reshape(-1) * config.dr
    if pair_capacity is None:
        n_max = max(count_pairs(np.asarray(lists[i].idx), positions[i], K.SUPPORT * h[i])
                    for i in live_ids)
        pair_capacity = int(math.ceil(n_max * pair_factor)) + 2
    k = max(int(nl.idx.shape[1]) for nl in lists)
    cells = max(int(nl.cell_list_capacity) for nl in lists)
    solids = None
    if solid_state is not None and config.uses_static_solid_pairs:
        idx = lists[0].idx if len(lists) == 1 else [lists[i].idx for i in live_ids]
        solids = nb.solid_pairs(spec, solid_state, K.SUPPORT * float(np.max(h[live_ids])),
                                config.dr, idx=idx, factor=headroom if headroom != 1.0 else 1.3,
                                moving=config.moving_mask(solid_state.n))
    caps = Capacities(k, cells, min(int(pair_capacity), k),
                      None if solids is None else solids.capacities)
    return Tables(lists, caps, solids)


def regrow(spec, tables: Tables, code: int, positions, live=None, lists=None) -> Tables:
    """The tables after an overflow `code` (`Capacities.grown`): new lists at `positions`
    where their capacities change, else `lists` (the lists the chunk handed back, still valid
    when only the pair table overflowed), else the old ones."""
    before, after = tables.capacities, tables.capacities.grown(code)
    solids = tables.solids
    if solids is not None and after.solids != before.solids:
        solids = solids.with_capacities(after.solids)
    if before.lists_change(after):
        new_lists = allocate_lists(spec, np.asarray(positions), live,
                                   min_capacity=after.neighbours,
                                   min_cell_capacity=after.cells)
        # jax-md may allocate more than asked where the particles now need it: the capacities
        # are what the lists hold
        after = dataclasses.replace(
            after, neighbours=max(int(nl.idx.shape[1]) for nl in new_lists),
            cells=max(int(nl.cell_list_capacity) for nl in new_lists))
    else:
        new_lists = tables.lists if lists is None else lists
    return Tables(new_lists, after, solids)


# -- the chunk scan ----------------------------------------------------------------------------

def _zero_info(dtype) -> StepInfo:
    z = lambda t: jnp.zeros((), t)  # noqa: E731
    no = jnp.asarray(False)
    return StepInfo(z(dtype), z(jnp.int32), z(dtype), z(dtype), z(jnp.int32), z(jnp.int32),
                    z(jnp.int32), no, no, no)


def make_chunk(step, n_steps: int, remat: bool = False, observe=None):
    """Scan `step` over at most `n_steps` steps: the one time loop of every driver.

    Towards a target time (`Simulation`, `Ensemble`): ``chunk(state, nbrs, params, t_target)
    -> (state, nbrs, code, StepInfo[n_steps])``; the step chooses its Δt (its rule, and the
    last steps split to land on ``t_target``).

    On a fixed schedule (`Rollout`, `BatchRollout`): ``chunk(state, nbrs, params, xs=xs,
    code=code, extra=extra) -> (state, nbrs, code, StepInfo[n_steps], extra, outs)``. `xs` is
    a dict of per-step inputs with leading axis `n_steps`: "dt", the step's Δt (a schedule:
    no target time), optionally "valid" (False: a no-op, e.g. the padding of a checkpointed
    segment), and anything `observe` reads. ``observe(extra, state, info, x) -> (extra, out)``
    runs after every scanned step, taken or not, on the state after it (observations, the
    rollout's diagnostics); `outs` stacks its `out`. `code` continues the bit mask of an
    earlier chunk (default 0).

    A step that raises a stop bit returns the state it started from (so the chunk hands back
    the last good state); the steps after it, or after the target, are no-ops (`lax.cond`).
    `remat` checkpoints each step (`jax.checkpoint`: reverse mode stores only its input).
    """
    if remat:
        step = jax.checkpoint(step)

    def guarded(carry, params, t_target, dt=None):
        if dt is not None:
            carry = (carry[0].replace(dt=dt.astype(carry[0].dt.dtype)),) + tuple(carry[1:])
        (new, nl, code), info = step(carry, params, t_target)
        bad = (code & STOP) != 0
        kept = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, a, b), carry[0], new)
        info = dataclasses.replace(info, taken=info.taken & ~bad,
                                   rejected=info.rejected & ~bad)
        return (kept, nl, code), info

    def chunk(state, nbrs, params, t_target=None, *, xs=None, code=None, extra=None):
        dtype = state.time.dtype
        zero = _zero_info(dtype)
        code = jnp.asarray(0, jnp.int32) if code is None else code
        if xs is None:  # towards t_target
            tiny = 16 * jnp.finfo(dtype).eps * jnp.maximum(1.0, jnp.abs(t_target))

            def body(carry, _):
                st, _, code = carry
                go = ((code & STOP) == 0) & (t_target - st.time > tiny)
                return lax.cond(go, lambda c: guarded(c, params, t_target),
                                lambda c: (c, zero), carry)

            (state, nbrs, code), infos = lax.scan(body, (state, nbrs, code), None,
                                                  length=n_steps)
            return state, nbrs, code, infos

        inf = jnp.asarray(jnp.inf, dtype)

        def scheduled(carry, x):
            core, ext = carry[:3], carry[3]
            go = (core[2] & STOP) == 0
            if "valid" in x:
                go = go & x["valid"]
            core, info = lax.cond(go, lambda c: guarded(c, params, inf, x["dt"]),
                                  lambda c: (c, zero), core)
            out = None
            if observe is not None:
                ext, out = observe(ext, core[0], info, x)
            return core + (ext,), (info, out)

        (state, nbrs, code, extra), (infos, outs) = lax.scan(
            scheduled, (state, nbrs, code, extra), xs, length=n_steps)
        return state, nbrs, code, infos, extra, outs

    return chunk


# -- the member axis ---------------------------------------------------------------------------

def tree_take(tree, i):
    """Member `i` (or the members of the index array `i`) of a stacked pytree."""
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def pad_members(tree, pad: int):
    """Append `pad` copies of member 0 (the padding of a sharded member axis)."""
    if pad == 0:
        return tree
    return jax.tree_util.tree_map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]), tree)


class MemberAxis:
    """The member axis of a batched driver: its devices, its padding to a multiple of their
    count, and the vmapped (and, over several devices, shard_mapped) function.

    devices: default all of ``jax.local_devices()`` when there are several, else none (a plain
    ``jit(vmap)``); fewer than two means none. With a mesh the member axis is sharded over a
    one-dimensional `jax.sharding.Mesh` (axis `BATCH`): each device advances its own members
    with no communication.
    """

    def __init__(self, n: int, devices: Optional[Sequence] = None):
        if devices is None:
            devices = jax.local_devices() if len(jax.local_devices()) > 1 else None
        self.devices = list(devices) if devices is not None else None
        if self.devices is not None and len(self.devices) < 2:
            self.devices = None
        n_dev = len(self.devices) if self.devices else 1
        self.n = int(n)
        self.n_padded = int(math.ceil(self.n / n_dev)) * n_dev
        self.pad = self.n_padded - self.n
        if self.devices is not None:
            self.mesh = Mesh(np.asarray(self.devices), (BATCH,))
            self.sharding = NamedSharding(self.mesh, PartitionSpec(BATCH))
        else:
            self.mesh = self.sharding = None

    def place(self, *trees):
        """The trees on the devices of the member axis (unchanged without a mesh)."""
        if self.sharding is None:
            return trees if len(trees) > 1 else trees[0]
        out = tuple(jax.device_put(t, self.sharding) for t in trees)
        return out if len(out) > 1 else out[0]

    def map(self, fn, jit: bool = True):
        """``fn`` over the member axis: ``jit(vmap(fn))``, or under `shard_map` on a mesh.
        All arguments and results carry the member axis first."""
        batched = jax.vmap(fn, axis_name=MEMBERS)
        if self.mesh is None:
            return jax.jit(batched) if jit else batched

        spec = PartitionSpec(BATCH)
        # check_vma=False: lax.custom_linear_solve (the CG) fails shard_map's varying-axes
        # check on its closed-over operator (jax 0.10); every value here is per member, so no
        # replication check is needed
        sharded = jax.shard_map(batched, mesh=self.mesh, in_specs=spec, out_specs=spec,
                                check_vma=False)
        return jax.jit(sharded, out_shardings=self.sharding) if jit else sharded


def synced_update(update_fn, skin: float):
    """A list update (`_neighbors.Update`) whose "rebuild?" decision is shared by the members
    of a vmap over axis `MEMBERS`.

    The update decides per list with ``lax.cond(any(|x - x_ref|² > (skin/2)²), rebuild,
    keep)``. Under ``vmap`` that predicate is batched, so the cond becomes a select that
    evaluates the rebuild for every member at every step (measured: 65 ms against a 48 ms step
    for 5k particles on the 2-core CPU; benchmarks/ensemble.py). Here the members first agree
    (a psum over the member axis, unbatched) whether any of them needs a rebuild; only then
    does every member rebuild (`_neighbors.rebuild`). A member may therefore rebuild earlier
    than it would alone: its list is still exact (a list rebuilt at the current positions),
    only the order of its neighbours, and so the last bits of its sums, can differ from a
    single run.
    """
    threshold_sq = (0.5 * skin) ** 2

    def update(position, nbrs, **kwargs):
        d2 = jnp.sum((position - nbrs.reference_position) ** 2, axis=-1)
        need = jnp.any(d2 > threshold_sq).astype(jnp.int32)
        need = jax.lax.psum(need, MEMBERS) > 0
        return jax.lax.cond(need, lambda nl: nb.rebuild(update_fn.spec, nl, position),
                            lambda nl: nl, nbrs)

    return update


def stack_lists(lists, n: int, sync_skin: Optional[float] = None):
    """Stack per-member jax-md lists into one list pytree ``[B, ...]``, padded to common
    capacities.

    The static fields (update and cell-list functions, capacities) come from the first list;
    the functions depend on the spec only. With `sync_skin` the update is `synced_update`
    (members rebuild together; to be called under a vmap with axis name `MEMBERS`).
    """
    k = max(int(nl.idx.shape[1]) for nl in lists)
    cells = max(int(nl.cell_list_capacity) for nl in lists)
    idx = [jnp.pad(nl.idx, ((0, 0), (0, k - nl.idx.shape[1])), constant_values=n)
           for nl in lists]
    update_fn = lists[0].update_fn
    if sync_skin is not None:
        update_fn = synced_update(update_fn, sync_skin)
    return dataclasses.replace(
        lists[0], idx=jnp.stack(idx),
        reference_position=jnp.stack([nl.reference_position for nl in lists]),
        error=tree_stack([nl.error for nl in lists]),
        max_occupancy=k, cell_list_capacity=cells, update_fn=update_fn)
