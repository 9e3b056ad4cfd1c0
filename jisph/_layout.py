"""Several scenes in one particle layout (the experiments of a laboratory series).

The experiments have different particle counts, so they cannot be stacked as they are.
`stack_scenes` gives every member the same layout

    [ fluid_i | padding up to F | solids_i (walls, dummies) | padding up to S ]

with F and S the largest fluid and solid counts of the members. Padding particles are
inactive fluid (`ParticleState.active` False: they never move, never enter a pair table, a
pressure unknown, a level or a time step) parked on a lattice below the scenes, one slot per
index and farther apart than the list cutoff, exactly like fluid that left through an open
end; the dummies' `mirror` indices are shifted with their block. The members share one
`SceneConfig` (one compiled step) and one search box (the union of theirs, extended over the
padding lattice); their `Params` may differ (u_ref, g, ...) except h/dr, which fixes the
list cutoff. `SceneBatch` feeds `simulate_batch` and `BatchRollout`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import _neighbors as nb
from ._scenes import list_cutoff
from ._state import Kind, ParticleState, Params, stack_params, tree_stack

__all__ = ["SceneBatch", "stack_scenes"]


@dataclasses.dataclass(frozen=True)
class SceneBatch:
    """Several scenes in one padded layout (module docstring).

    Attributes:
      config: the shared `SceneConfig`.
      spec: the union `NeighborSpec` (box over every member and the padding lattice).
      state: `ParticleState` with leaves ``[B, N, ...]`` (N = F + S).
      params: `Params` with ``[B]`` leaves: each member's scene params.
      scenes: the member scenes, as given.
      fluid_slots: F, the fluid block size; member i's fluid is slots 0 .. n_fluid[i] − 1.
      n_fluid, n_solid: ``[B]`` real fluid and solid counts.
      index: per member the ``[N_i]`` slots of its own particles in the padded layout.
    """

    config: object
    spec: nb.NeighborSpec
    state: ParticleState
    params: Params
    scenes: tuple
    fluid_slots: int
    n_fluid: np.ndarray
    n_solid: np.ndarray
    index: tuple

    @property
    def n(self) -> int:
        return len(self.scenes)

    def member(self, i: int, state: Optional[ParticleState] = None) -> ParticleState:
        """Member i's own particles (padding dropped) of a batched `state` (default: the
        initial one), in its scene's original order."""
        st = self.state if state is None else state
        idx = jnp.asarray(self.index[i])
        return jax.tree_util.tree_map(lambda a: a[i][idx] if a.ndim > 1 else a[i], st)


def _check_compatible(scenes):
    first = scenes[0].config
    for i, sc in enumerate(scenes[1:], start=1):
        if sc.config != first:
            diff = [f"{f.name} = {getattr(first, f.name)!r} vs {getattr(sc.config, f.name)!r}"
                    for f in dataclasses.fields(first)
                    if getattr(first, f.name) != getattr(sc.config, f.name)]
            raise ValueError(f"experiments 0 and {i} differ in their SceneConfig ("
                             + "; ".join(diff) + "): experiments batched together share one "
                             "compiled step; build them with the same solver settings and dr")
        h0, h = float(scenes[0].params.h_over_dr), float(sc.params.h_over_dr)
        if h != h0:
            raise ValueError(f"experiments 0 and {i} differ in h/dr ({h0:g} vs {h:g}), which "
                             "fixes the shared neighbour-list cutoff")
        t0, t = float(scenes[0].state.time), float(sc.state.time)
        if t != t0:
            raise ValueError(f"experiments 0 and {i} start at different times ({t0:g} s vs "
                             f"{t:g} s)")


def stack_scenes(scenes: Sequence) -> SceneBatch:
    """Stack scenes that share a `SceneConfig` into one padded `SceneBatch`.

    Raises ValueError naming the first differing `SceneConfig` field (or h/dr, or the start
    time) of two experiments.
    """
    scenes = tuple(scenes)
    if not scenes:
        raise ValueError("stack_scenes needs at least one scene")
    _check_compatible(scenes)
    config = scenes[0].config
    dtype = config.jdtype
    kinds = [np.asarray(sc.state.kind) for sc in scenes]
    n_fluid = np.array([int(np.sum(k == int(Kind.FLUID))) for k in kinds])
    for i, k in enumerate(kinds):  # the builders put fluid first; the layout relies on it
        if np.any(k[: n_fluid[i]] != int(Kind.FLUID)):
            raise ValueError(f"experiment {i}: its fluid particles are not the first "
                             f"{n_fluid[i]} (scenes built by jisph's builders are)")
    n_solid = np.array([len(k) for k in kinds]) - n_fluid
    F, S = int(n_fluid.max()), int(n_solid.max())
    N = F + S

    # padding lattice below every member, slots farther apart than the list cutoff. With a
    # park lattice (open ends) a padding particle takes the park slot of its own index, which
    # no real particle of its member can take (a real particle parks in the slot of its
    # index); otherwise the k-th padding particle of a member takes slot k of a square lattice.
    p0 = scenes[0].params
    r_cut = list_cutoff(p0, config)
    n_pad = N - (n_fluid + n_solid)
    if config.park is not None:
        x0, y0, spacing, columns = config.park
        n_slots = N
    else:
        lo = np.min([np.asarray(sc.state.position).min(axis=0) for sc in scenes], axis=0)
        spacing = 1.05 * (r_cut + config.skin * config.dr)
        n_slots = max(1, int(n_pad.max()))
        columns = max(1, int(math.ceil(math.sqrt(n_slots))))
        x0, y0 = float(lo[0]), float(lo[1] - 2.0 * r_cut)
    slot = np.arange(n_slots)
    lattice = np.stack([x0 + (slot % columns) * spacing, y0 - (slot // columns) * spacing], 1)

    states, index = [], []
    for i, sc in enumerate(scenes):
        st = jax.tree_util.tree_map(np.asarray, sc.state)
        nf, ns = int(n_fluid[i]), int(n_solid[i])
        idx = np.concatenate([np.arange(nf), F + np.arange(ns)])
        index.append(idx)
        pads = np.setdiff1d(np.arange(N), idx)
        pos = np.zeros((N, 2))
        pos[pads] = lattice[pads] if config.park is not None else lattice[: len(pads)]
        pos[idx] = st.position
        kind = np.full(N, int(Kind.FLUID), np.int32)
        kind[idx] = st.kind
        active = np.zeros(N, bool)
        active[idx] = st.active
        mirror = np.arange(N, dtype=np.int32)
        # a dummy's mirror is a wall particle of the solid block: shift it with the block
        m = st.mirror.astype(np.int64)
        mirror[idx] = np.where(m >= nf, m - nf + F, m)

        def spread(a, fill):
            out = np.full((N,) + a.shape[1:], fill, a.dtype)
            out[idx] = a
            return out

        rho0 = float(sc.params.rho0)
        states.append(ParticleState(
            position=jnp.asarray(pos, dtype), velocity=jnp.asarray(spread(st.velocity, 0.0)),
            pressure=jnp.asarray(spread(st.pressure, 0.0)),
            density=jnp.asarray(spread(st.density, rho0)),
            rho_ref=jnp.asarray(spread(st.rho_ref, rho0)), kind=jnp.asarray(kind),
            active=jnp.asarray(active), mirror=jnp.asarray(mirror),
            normal=jnp.asarray(spread(st.normal, 0.0)),
            time=jnp.asarray(st.time), dt=jnp.asarray(st.dt), step=jnp.asarray(st.step)))
    state = tree_stack(states)

    # the union search box, extended over the padding lattice
    margin = 2.0 * r_cut
    lo = np.min([np.asarray(sc.spec.origin) for sc in scenes], axis=0)
    hi = np.max([np.asarray(sc.spec.origin) + np.asarray(sc.spec.box) for sc in scenes], axis=0)
    lo = np.minimum(lo, lattice.min(axis=0) - margin)
    hi = np.maximum(hi, lattice.max(axis=0) + margin)
    # rows from F on are solids or inactive padding: neither needs the fluid-only terms
    spec = dataclasses.replace(scenes[0].spec, origin=tuple(float(v) for v in lo),
                               box=tuple(float(v) for v in hi - lo), fluid_rows=F)
    params = stack_params([sc.params for sc in scenes], dtype)
    return SceneBatch(config, spec, state, params, scenes, F, n_fluid, n_solid, tuple(index))
