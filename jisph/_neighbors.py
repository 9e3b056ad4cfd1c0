"""Neighbour search: a thin layer over `jax_md.partition` with explicit, bounded growth.

Two tables, both of fixed capacity:

1. the jax-md cell-list neighbour list (Dense format, ``idx[N, K]``, padding = N), built with
   the cutoff ``2h + 2·max_step_displacement`` and a skin ``dr_threshold`` so it is rebuilt
   only when some particle has moved more than half the skin since the last build;
2. each step, the pairs closer than 2h at the predicted positions are packed into a smaller
   table ``pairs[N, K2]`` (`prune`), so the PPE mat-vec — the bulk of the work — touches only
   real pairs.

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
    # jax-md imports flax, e3nn and more (several seconds): only on paths that simulate.
    # Its module code and its cell-list update mix int32/int64 and float32/int64 operands,
    # which JAX's strict dtype promotion refuses: jax-md always runs under the standard rule
    # (our own stages are strict-clean, tests/test_portability.py).
    with jax.numpy_dtype_promotion("standard"):
        from jax_md import partition, space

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
    k = nbrs.idx.shape[1]
    if k < min_capacity:
        with jax.numpy_dtype_promotion("standard"):
            nbrs = fns.allocate(x, extra_capacity=min_capacity - k)
    if nbrs.cell_list_capacity is None:
        raise ValueError(
            f"the neighbour search box {spec.box} is smaller than 3 cutoffs ({spec.r_cutoff:.4g}) "
            "in some direction, so jax-md would fall back to an O(N^2) search; enlarge the domain"
        )
    cap = max(int(math.ceil(nbrs.cell_list_capacity * spec.cell_capacity_factor)),
              min_cell_capacity)
    nbrs = dataclasses.replace(nbrs, cell_list_capacity=cap)
    return nbrs


def update(spec: NeighborSpec, nbrs, position):
    """Traced update; rebuilds only when a particle moved more than half the skin."""
    with jax.numpy_dtype_promotion("standard"):  # jax-md is not strict-clean (see _partition)
        return nbrs.update(spec.shifted(position))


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


def prune(idx, position, include, radius, capacity: int):
    """Pack the pairs closer than `radius` into a table of `capacity` slots per particle.

    Args:
      idx: ``[N, K]`` neighbour indices (padding = N).
      position: ``[N, 2]`` positions at which distances are measured.
      include: ``[N]`` bool; particles that take part (inactive ones do not).
      radius: traced scalar (2h).
      capacity: static K2.

    Returns:
      ``(pairs[N, K2], overflow)``: pairs padded with N; overflow is True if some particle had
      more than K2 neighbours inside `radius` (the table is then incomplete and the step must
      be rerun with a larger capacity).
    """
    n, k = idx.shape
    j = jnp.minimum(idx, n - 1)
    d = position[:, None, :] - position[j]
    d2 = jnp.sum(d * d, axis=-1)
    keep = (idx < n) & (d2 < radius * radius) & include[:, None] & include[j]
    slot = jnp.cumsum(keep, axis=1) - 1
    count = jnp.sum(keep, axis=1)
    slot = jnp.where(keep & (slot < capacity), slot, capacity)
    rows = jnp.broadcast_to(jnp.arange(n)[:, None], (n, k))
    out = jnp.full((n, capacity + 1), n, dtype=idx.dtype)
    out = out.at[rows, slot].set(jnp.where(keep, idx, n), mode="drop")
    return out[:, :capacity], jnp.max(count) > capacity
