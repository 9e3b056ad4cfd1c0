"""Neighbour search: a thin layer over `jax_md.partition` with explicit, bounded growth.

Two tables, both of fixed capacity:

1. the jax-md cell-list neighbour list (Dense format, ``idx[N, K]``, padding = N), built with
   the cutoff ``2h + 2·max_step_displacement`` and a skin ``dr_threshold`` so it is rebuilt
   only when some particle has moved more than half the skin since the last build;
2. each step, the pairs closer than 2h at the predicted positions are packed into a smaller
   table ``pairs[N, K2]`` (`prune`), so the PPE mat-vec — the bulk of the work — touches only
   real pairs.

The list is rebuilt by `rebuild`, on jax-md's cell list with one compaction of our own (jax-md
computes every candidate's distance twice); the table equals jax-md's slot for slot (D18).
Overflow of either table (or of a jax-md cell) sets a bit in the step's result code. The host
then grows the capacity by `GROWTH` from the chunk's start state and reruns the chunk: a result
is never computed from an overflowed table. jax-md sizes cells from the initial occupancy times
its capacity multiplier (1.25); `cell_capacity_factor` can raise that further at allocation.
The default, 1.0, is measured: a rebuild costs 74 ms against 114 ms with 1.6 (9.3k particles,
PySPH's dam break at t = 0.2 s; the cost is jax-md's N x 9 cells x capacity candidate table),
the whole dam break runs 12 % faster, and neither it nor Martin & Moyce (a/dr = 20), the hump
(2 s), SPHERIC (0.3 s) or Koshizuka (0.1 s) overflowed a cell. An overflow still costs only a
reallocation with 1.5 x the cells and a chunk rerun (the loop TRAPS.md describes came from
reallocating without growing).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._results import Code

GROWTH = 1.5  # capacity growth factor on overflow
MAX_REALLOCATIONS = 6  # per chunk, before the run stops with an error


def _partition():
    # jax-md's package __init__ imports every module (energy, rigid_body, nn with flax and
    # e3nn): about 10 s and 190 small compiles per process (measured: a `Simulation` of a
    # 602-particle column 12.5 s, 10.1 s of it `import jax_md`), paid by every CLI call.
    # partition and space need only util and dataclasses, so unless the package is already
    # imported they are loaded under a bare package module that is dropped again afterwards:
    # a later `import jax_md` runs the full __init__ and finds these submodules in place.
    # jax-md's module code and its cell-list update mix int32/int64 and float32/int64
    # operands, which JAX's strict dtype promotion refuses: jax-md always runs under the
    # standard rule (our own stages are strict-clean, tests/test_portability.py).
    import importlib
    import importlib.util
    import sys

    with jax.numpy_dtype_promotion("standard"):
        if "jax_md" in sys.modules:
            from jax_md import partition, space
        else:
            sys.modules["jax_md"] = importlib.util.module_from_spec(
                importlib.util.find_spec("jax_md"))
            try:
                partition = importlib.import_module("jax_md.partition")
                space = importlib.import_module("jax_md.space")
            finally:
                del sys.modules["jax_md"]
    return partition, space


@dataclasses.dataclass(frozen=True)
class NeighborSpec:
    """Static description of the neighbour search of a scene.

    Attributes:
      origin: ``[2]`` lower-left corner of the search box (positions are shifted by it).
      box: ``[2]`` size of the search box; every active particle must stay inside it.
      r_cutoff: list cutoff (2h + 2·max_step_displacement).
      skin: jax-md ``dr_threshold``.
      capacity_multiplier: jax-md's head room on the neighbour count at allocation.
      cell_capacity_factor: extra head room on the jax-md cell capacity (see the module note).
      fluid_rows: with the particles ordered fluid first (as `_geometry.build` orders them),
        the number of fluid particles: the terms that only fluid needs (viscosity, the
        pressure gradient, the wall guard, shifting) then run on the pair rows of the first
        `fluid_rows` particles, and wall and dummy rows, which never move, skip them. None: all
        rows (any order).
    """

    origin: tuple
    box: tuple
    r_cutoff: float
    skin: float
    capacity_multiplier: float = 1.25
    cell_capacity_factor: float = 1.0
    fluid_rows: Optional[int] = None

    def fns(self):
        partition, space = _partition()
        displacement, _ = space.free()
        return partition.neighbor_list(
            displacement,
            np.asarray(self.box, dtype=np.float64),
            self.r_cutoff,
            dr_threshold=self.skin,
            capacity_multiplier=self.capacity_multiplier,
            format=partition.NeighborListFormat.Dense,
        )

    def shifted(self, position):
        return position - jnp.asarray(self.origin, dtype=position.dtype)


def check_fluid_rows(spec: NeighborSpec, state):
    """Raise if an active fluid particle sits at or after row `spec.fluid_rows` (host)."""
    if spec.fluid_rows is None:
        return
    kind, active = np.asarray(state.kind), np.asarray(state.active)
    late = np.nonzero((kind[..., spec.fluid_rows:] == 0) & active[..., spec.fluid_rows:])
    if len(late[-1]):
        raise ValueError(
            f"NeighborSpec.fluid_rows = {spec.fluid_rows}, but particle "
            f"{spec.fluid_rows + int(late[-1][0])} is active fluid: order the particles fluid "
            "first (as _geometry.build does) or set fluid_rows=None")


def allocate(spec: NeighborSpec, position, min_capacity: int = 0, min_cell_capacity: int = 0):
    """Allocate a neighbour list on the host (not jit-able: its shape depends on the data).

    Args:
      spec: the scene's `NeighborSpec`.
      position: ``[N, 2]`` positions.
      min_capacity: at least this many neighbour slots per particle (used when growing).
      min_cell_capacity: at least this many particles per cell (used when growing).
    """
    fns = spec.fns()
    x = spec.shifted(position)
    with jax.numpy_dtype_promotion("standard"):  # jax-md is not strict-clean
        nbrs = fns.allocate(x)
    if nbrs.cell_list_capacity is None:
        raise ValueError(
            f"the neighbour search box {spec.box} is smaller than 3 cutoffs ({spec.r_cutoff:.4g}) "
            "in some direction, so jax-md would fall back to an O(N^2) search; enlarge the domain"
        )
    cells = nbrs.cell_list_capacity  # jax-md's estimate from these positions
    k = nbrs.idx.shape[1]
    if k < min_capacity:
        # jax-md adds extra_capacity to the cell capacity as well; the cells keep their own
        # estimate (measured, hump at dr = 0.025: a list grown from 47 to 71 slots took 44
        # instead of 20 particles per cell, and a rebuild cost 31.8 ms instead of 8.6 ms)
        with jax.numpy_dtype_promotion("standard"):
            nbrs = fns.allocate(x, extra_capacity=min_capacity - k)
    # the candidates (9 cells x capacity in 2D) must hold the list's slots
    cap = max(int(math.ceil(cells * spec.cell_capacity_factor)), min_cell_capacity,
              -(-nbrs.idx.shape[1] // 9))
    return dataclasses.replace(nbrs, cell_list_capacity=cap, update_fn=Update(spec))


def update(spec: NeighborSpec, nbrs, position):
    """Traced update; rebuilds only when a particle moved more than half the skin (the list's
    `update_fn`: `Update` from `allocate`, or an ensemble's synchronised wrapper of it)."""
    with jax.numpy_dtype_promotion("standard"):  # jax-md is not strict-clean (see _partition)
        return nbrs.update(spec.shifted(position))


@dataclasses.dataclass(frozen=True)
class Update:
    """A list's update function (jax-md's `update_fn` slot): jax-md's rule, rebuild when a
    particle has moved more than half the skin since the last rebuild, with `rebuild`. Equal
    for equal specs, so lists allocated apart keep one compiled program."""

    spec: NeighborSpec

    def __call__(self, x, nbrs, **kwargs):
        moved = jnp.sum((x - nbrs.reference_position) ** 2, axis=-1)
        return jax.lax.cond(jnp.any(moved > (0.5 * self.spec.skin) ** 2),
                            lambda: rebuild(self.spec, nbrs, x), lambda: nbrs)


def rebuild(spec: NeighborSpec, nbrs, x):
    """The list of `nbrs` rebuilt at the shifted positions `x` (traced), equal to jax-md's.

    jax-md builds the cell list, gathers the 3² cells' particles and their distances into a
    candidate table ``[N, 9·cell capacity]`` (180 per particle in our scenes, for about 55
    slots), keeps those inside the cutoff, then prunes that table again: it gathers the
    candidates' positions a second time, recomputes every distance and compacts by a scatter.
    Here the distances of the first pass are kept and compacted directly, in the same order,
    so the table equals jax-md's slot for slot (tests/test_neighbors.py); measured at mid-run
    with the skin 0.9 dr, the rebuild of Martin & Moyce (a/dr = 20, 2006 particles) and of the
    4.9k column: 9.4 → 3.5 ms and 36.4 → 11-13 ms against jax-md's (D18). Overflow of a cell
    or of the list's slots sets jax-md's error bits, as its own update does."""
    partition, _ = _partition()
    pec = partition.PartitionErrorCode
    n = x.shape[0]
    cap = nbrs.cell_list_capacity
    k = nbrs.max_occupancy
    with jax.numpy_dtype_promotion("standard"):  # jax-md's cell list is not strict-clean
        cl = nbrs.cell_list_fn.update(x, cap)
    buf = cl.id_buffer.shape[:2]  # (cells along y, cells along x)
    shifts = jnp.asarray([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)], jnp.int32)
    cell = jnp.mod(cl.particle_cell_id[:, None, :].astype(jnp.int32) + shifts[None],
                   jnp.asarray(buf[::-1], jnp.int32))
    cell = (cell[..., 0] + cell[..., 1] * buf[1]).reshape(-1)
    # (the gathers as measured fastest on the CPU: ids converted before the take, 0.22 against
    # 1.32 ms after it; positions by component from the particles', which the cells' buffer
    # copies, 0.32 against 3.73 ms for the [N, 180, 2] buffer; 2006 particles, D18)
    ids = jnp.take(cl.id_buffer.reshape(-1, cap).astype(jnp.int32), cell, axis=0)
    ids = ids.reshape(n, 9 * cap)
    far = jnp.full((1,), jnp.inf, x.dtype)  # an empty slot (id n) is at infinity
    d2 = 0.0
    for c in range(x.shape[1]):
        d = x[:, c:c + 1] - jnp.concatenate([x[:, c], far])[ids]
        d2 = d2 + d * d
    cutoff = spec.r_cutoff + spec.skin  # jax-md's list radius: the cutoff plus the skin
    keep = (d2 < cutoff ** 2) & (ids < n) & (ids != jnp.arange(n, dtype=jnp.int32)[:, None])
    slot = _cumsum_rows(keep)
    count = slot[:, -1]
    slot = jnp.where(keep, slot - 1, k)
    idx = jnp.full((n, k + 1), n, jnp.int32)
    idx = idx.at[jnp.arange(n)[:, None], slot].set(ids, mode="drop")[:, :k]
    err = nbrs.error.update(pec.CELL_LIST_OVERFLOW, cl.did_buffer_overflow)
    err = err.update(pec.NEIGHBOR_LIST_OVERFLOW, jnp.max(count) > k)
    return dataclasses.replace(nbrs, idx=idx.astype(nbrs.idx.dtype), reference_position=x,
                               error=err)


def error_bits(nbrs):
    """Translate jax-md's error mask into `Code` bits (traced)."""
    partition, _ = _partition()
    code = nbrs.error.code.astype(jnp.int32)
    nl = jnp.where(code & int(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW) != 0,
                   int(Code.NEIGHBOR_OVERFLOW), 0)
    cl = jnp.where(code & int(partition.PartitionErrorCode.CELL_LIST_OVERFLOW) != 0,
                   int(Code.CELL_OVERFLOW), 0)
    return (nl | cl).astype(jnp.int32)


def grown(spec: NeighborSpec, nbrs, position, code: int):
    """Reallocate after an overflow, growing what overflowed by `GROWTH` (host)."""
    k = nbrs.idx.shape[1]
    cells = nbrs.cell_list_capacity or 0
    min_k = int(math.ceil(k * GROWTH)) if code & Code.NEIGHBOR_OVERFLOW else k
    min_c = int(math.ceil(cells * GROWTH)) if code & Code.CELL_OVERFLOW else cells
    return allocate(spec, position, min_capacity=min_k, min_cell_capacity=min_c)


def _cumsum_rows(keep):
    """``cumsum(keep, axis=1)`` in int32 as a scan over the columns: XLA lowers jnp.cumsum to
    a reduce_window whose cost grows with the row length squared; the scan was 2.0x faster
    over the rebuild's 180 candidates (4859 rows: 1.93 against 3.97 ms) and 1.3x over the
    prune's 55 slots (CPU, D18). Integer sums: the same result exactly."""
    def column(total, col):
        total = total + col
        return total, total

    _, out = jax.lax.scan(column, jnp.zeros(keep.shape[0], jnp.int32),
                          keep.T.astype(jnp.int32))
    return out.T


def prune(idx, position, include, radius, capacity: int, start: int = 0, neighbour=None):
    """Pack the pairs closer than `radius` into a table of `capacity` slots per particle.

    Args:
      idx: ``[R, K]`` neighbour indices (padding = N) of the particles from row `start`.
      position: ``[N, 2]`` positions at which distances are measured.
      include: ``[N]`` bool; particles that take part (inactive ones do not).
      radius: traced scalar (2h).
      capacity: static K2.
      start: (static) the particle of the first row of `idx`.
      neighbour: optional ``[N]`` bool; only these particles are kept as neighbours.

    Returns:
      ``(pairs[R, K2], overflow)``: pairs padded with N; overflow is True if some particle had
      more than K2 neighbours inside `radius` (the table is then incomplete and the step must
      be rerun with a larger capacity).
    """
    r, k = idx.shape
    n = position.shape[0]
    j = jnp.minimum(idx, n - 1)
    # by component: 0.26 against 0.94-1.05 ms for [N, K, 2] differences summed over the last
    # axis (2006 x 55, CPU); only which pairs sit within an ulp of the radius may differ, where
    # W and ∇W vanish (D18)
    d2 = 0.0
    for c in range(position.shape[1]):
        d = position[start: start + r, c:c + 1] - position[:, c][j]
        d2 = d2 + d * d
    keep = (idx < n) & (d2 < radius * radius) & include[start: start + r, None] & include[j]
    if neighbour is not None:
        keep = keep & neighbour[j]
    slot = _cumsum_rows(keep) - 1
    count = slot[:, -1] + 1
    slot = jnp.where(keep & (slot < capacity), slot, capacity)
    rows = jnp.broadcast_to(jnp.arange(r)[:, None], (r, k))
    out = jnp.full((r, capacity + 1), n, dtype=idx.dtype)
    out = out.at[rows, slot].set(jnp.where(keep, idx, n), mode="drop")
    return out[:, :capacity], jnp.max(count) > capacity


@dataclasses.dataclass(frozen=True)
class SolidPairs:
    """The pairs between two solid particles, found once: walls and dummies never move.

    With the particles ordered fluid first (`NeighborSpec.fluid_rows`), the step then builds
    its per-step pair tables only for what moves: the fluid rows with all their neighbours and
    the solid rows with their fluid neighbours alone, in `blocks` of consecutive rows (the wall
    line, then the dummies, as `_geometry.build` orders them), each with its own number of
    slots. The solid-solid pairs enter the PPE (8) through `wall_idx`: the reduced operator
    Eᵀ L E sums a dummy's row into its wall particle's and maps a dummy column onto its wall
    particle, so the solid-solid part of L folds into a static graph on the wall particles (a
    pair within one wall-dummy group cancels), whose few partners per wall particle become
    extra, static columns of the wall line's block. Their weights a_ij use the reference density
    (solids carry no summation density in the operator) and are evaluated from `r2` each
    step, so a new h or ρ0 in `Params` stays exact. Built on the host by `solid_pairs`.

    Attributes:
      i, j: ``[P]`` both directions of every solid-solid pair within the list cutoff.
      r2: ``[P]`` |x_i − x_j|².
      slot: ``[P]`` flat index into the folded ``[Nw, Kc]`` table of the pair (Nw·Kc, dropped,
        for a pair within one wall-dummy group).
      wall_idx: ``[Nw, Kc]`` folded partners (wall particles; padding N) of the rows of block
        `wall_block`, which holds every wall particle.
      blocks: (static) ``((first row, rows, fluid slots), ...)`` covering the rows from
        `NeighborSpec.fluid_rows` to N.
      wall_block: (static) the block of the wall line.
    """

    i: jax.Array
    j: jax.Array
    r2: jax.Array
    slot: jax.Array
    wall_idx: jax.Array
    blocks: tuple
    wall_block: int

    @property
    def capacities(self) -> tuple:
        return tuple(c for _, _, c in self.blocks)

    def grown(self) -> "SolidPairs":
        return dataclasses.replace(self, blocks=tuple(
            (r0, nr, int(math.ceil(c * GROWTH))) for r0, nr, c in self.blocks))

    def with_capacities(self, capacities) -> "SolidPairs":
        return dataclasses.replace(self, blocks=tuple(
            (r0, nr, int(c)) for (r0, nr, _), c in zip(self.blocks, capacities)))


jax.tree_util.register_dataclass(
    SolidPairs, data_fields=["i", "j", "r2", "slot", "wall_idx"],
    meta_fields=["blocks", "wall_block"])


def solid_pairs(spec: NeighborSpec, state, support: float, dr: float, idx=None,
                factor: float = 1.3, moving=None) -> Optional[SolidPairs]:
    """The static solid-solid pairs of `state` (host; None without `spec.fluid_rows`).

    `support` is 2h. The fluid slots of a block of solid rows: 1.3× the most lattice sites
    (spacing dr) within 2h on the fluid side of a row's wall normal that no solid takes, or
    1.3× the most fluid a row has now in the neighbour list `idx` (one ``[N, K]`` table, or a
    sequence of them: the members of an ensemble, which share the walls), if more; they grow
    on overflow like the pair table. `moving` (``[N]`` bool, `SceneConfig.moving_mask`): the
    particles of a moving body; its pairs with the fixed solids change as it moves, so they
    are left out (the body's own pairs stay: it moves as a whole).
    """
    if spec.fluid_rows is None:
        return None
    start = int(spec.fluid_rows)
    x = np.asarray(state.position, np.float64)
    if start >= len(x):
        return None  # no solids
    kind, mirror = np.asarray(state.kind), np.asarray(state.mirror)
    normal = np.asarray(state.normal, np.float64)
    n = len(x)
    solid = kind != 0
    if np.any(solid[:start]):
        raise ValueError(f"NeighborSpec.fluid_rows = {start}, but particle "
                         f"{int(np.argmax(solid[:start]))} before it is a wall or dummy")
    # all pairs within the list cutoff, from a cell sort of the solids (host, once)
    rc = float(spec.r_cutoff)
    si = np.nonzero(solid)[0]
    xs = x[si]
    cell = np.floor((xs - xs.min(axis=0)) / rc).astype(np.int64)
    buckets: dict = {}
    for pos, c in enumerate(map(tuple, cell)):
        buckets.setdefault(c, []).append(pos)
    ii, jj = [], []
    for (cx, cy), own in buckets.items():
        own = np.asarray(own)
        near = np.concatenate([np.asarray(buckets.get((cx + ox, cy + oy), []), int)
                               for ox in (-1, 0, 1) for oy in (-1, 0, 1)])
        d2 = np.sum((xs[own][:, None, :] - xs[near][None, :, :]) ** 2, axis=-1)
        a, b = np.nonzero((d2 < rc * rc) & (own[:, None] != near[None, :]))
        ii.append(own[a])
        jj.append(near[b])
    i = si[np.concatenate(ii)] if ii else np.zeros(0, int)
    j = si[np.concatenate(jj)] if jj else np.zeros(0, int)
    if moving is not None:
        moving = np.asarray(moving, bool)
        same = moving[i] == moving[j]
        i, j = i[same], j[same]
    o = np.lexsort((j, i))
    i, j = i[o], j[o]
    r2 = np.sum((x[i] - x[j]) ** 2, axis=1)
    # fluid slots per block of consecutive rows of one kind
    k = int(math.ceil(support / dr))
    g = np.arange(-k, k + 1) * dr
    sites = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    sites = sites[(np.sum(sites**2, 1) > 0) & (np.sum(sites**2, 1) < support**2)]
    front = sites @ normal[start:].T <= 1e-9 * dr  # [sites, rows]: on the fluid side
    within = r2 < support * support
    d = x[j] - x[i]
    mine = within & (np.sum(d * normal[i], 1) <= 1e-9 * dr)
    free = np.maximum(np.sum(front, 0) - np.bincount(i[mine] - start, minlength=n - start), 0)
    tables = [] if idx is None else [idx] if hasattr(idx, "shape") else list(idx)
    for table in tables:  # the fluid each solid row has now
        table = np.asarray(table)[start:]
        jn = np.minimum(table, n - 1)
        d2 = np.sum((x[start:, None, :] - x[jn]) ** 2, axis=-1)
        have = np.sum((table < n) & (kind[jn] == 0) & (d2 < support * support), axis=1)
        free = np.maximum(free, have)
    edges = np.flatnonzero(np.diff(kind[start:])) + 1
    blocks = []
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, n - start]):
        cap = int(math.ceil(factor * int(free[lo:hi].max()))) + 2
        blocks.append((start + int(lo), int(hi - lo), cap))
    # fold onto the wall particles: row mirror(i), column mirror(j); same group cancels
    walls = np.flatnonzero(kind == 1)
    wall_block = [b for b, (r0, nr, _) in enumerate(blocks)
                  if len(walls) and r0 <= walls[0] and walls[-1] < r0 + nr]
    if len(walls) and not wall_block:
        raise ValueError("solid_pairs: the wall particles are not one block of rows (order "
                         "them fluid, walls, dummies, as _geometry.build does)")
    wall_block = wall_block[0] if wall_block else 0
    r0, nr = blocks[wall_block][:2]
    wi, wj = mirror[i], mirror[j]
    other = wi != wj
    uniq, inv = np.unique((wi[other] - r0).astype(np.int64) * n + wj[other],
                          return_inverse=True)
    urow = uniq // n
    first = np.searchsorted(urow, np.arange(nr))
    col = np.arange(len(uniq)) - first[urow]
    kc = int(col.max()) + 1 if len(uniq) else 1
    wall_idx = np.full((nr, kc), n, np.int32)
    wall_idx[urow, col] = uniq % n
    slot = np.full(len(i), nr * kc, np.int64)
    slot[other] = urow[inv] * kc + col[inv]
    dt = jnp.asarray(state.position).dtype
    return SolidPairs(jnp.asarray(i, jnp.int32), jnp.asarray(j, jnp.int32),
                      jnp.asarray(r2, dt), jnp.asarray(slot, jnp.int32),
                      jnp.asarray(wall_idx, jnp.int32), tuple(blocks), wall_block)
