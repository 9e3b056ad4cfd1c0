"""Several experiments at once: scenes stacked into one particle layout, run and
differentiated together through the ensemble path.

A laboratory series (one flume, several reservoir or tailwater depths; one tank, several
column heights) is calibrated best against all its runs at once: one β or μ must fit them
all. The experiments have different particle counts, so they cannot be stacked as they are.
`stack_scenes` gives every member the same layout

    [ fluid_i | padding up to F | solids_i (walls, dummies) | padding up to S ]

with F and S the largest fluid and solid counts of the members. Padding particles are
inactive fluid (`ParticleState.active` False: they never move, never enter a pair table, a
pressure unknown, a level or a time step) parked on a lattice below the scenes, one slot per
index and farther apart than the list cutoff, exactly like fluid that left through an open
end; the dummies' `mirror` indices are shifted with their block. The members share one
`SceneConfig` (one compiled step) and one search box (the union of theirs, extended over the
padding lattice); their `Params` may differ (u_ref, g, ...) except h/dr, which fixes the
list cutoff.

`SceneBatch` feeds `simulate_batch` (forward runs of every experiment, sharded over devices)
and `BatchRollout`, the vmapped differentiable rollout behind the multi-experiment
`Objective` and `calibrate` (`_calibrate`): the calibrated parameters are shared, each member
keeps its own other parameters, and each member's levels come from its own `LevelGauge`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import _kernels as K
from . import _neighbors as nb
from ._calibrate import RolloutInfo, Rollout, gauge_for
from ._ensemble import MEMBERS, member_lists, stack_lists, stack_params, _tree_stack
from ._scenes import list_cutoff
from ._simulate import count_pairs
from ._state import Kind, ParticleState, Params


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
    state = _tree_stack(states)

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


class BatchRollout(Rollout):
    """A `Rollout` of several experiments at once: ``levels(params)`` returns the levels of
    every member at its own observation points, concatenated in member order.

    The members advance together on one fixed-step schedule through the union of their
    observation times (so every member's times are hit exactly), as ``jax.vmap`` of
    `Rollout.trajectory` over (member params, state, neighbour list), one compile for all;
    with several `devices` the member axis is sharded with ``shard_map`` over a one-dimensional
    mesh (axis "batch"), each device advancing its own members with no communication (the
    batch is padded with copies of member 0, whose levels are dropped). The neighbour lists
    rebuild together (`_ensemble._synced_update`).

    Args:
      experiments: a `SceneBatch`, or scenes to `stack_scenes`.
      observations: per member ``(t_obs[M_i], x_obs[M_i])``.
      shared: the `Params` fields that `levels(params)` sets for every member (the
        calibrated ones); the other fields are each member's own (its scene's params).
      devices: devices to shard the members over (default: all local devices if several).
      gauges: per member `LevelGauge` keyword arguments (``width``, ``bed``, ``x_range``).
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
        self._set_schedule(float(batch.state.time[0]), dt_max,
                           [sc.params for sc in batch.scenes])
        self.member_slot = [np.searchsorted(self.times, t).astype(np.int32) for t, _ in obs]
        gauges = gauges or [{}] * batch.n
        self.gauges = [gauge_for(sc, **dict(gauges[i])) for i, sc in enumerate(batch.scenes)]
        self.fluid_index = np.arange(batch.fluid_slots)

        # devices and padding of the member axis
        if devices is None:
            devices = jax.local_devices() if len(jax.local_devices()) > 1 else None
        self.devices = list(devices) if devices is not None and len(devices) > 1 else None
        n_dev = len(self.devices) if self.devices else 1
        self.n_members = batch.n
        self.n_padded = int(math.ceil(batch.n / n_dev)) * n_dev
        pad = self.n_padded - batch.n
        take = list(range(batch.n)) + [0] * pad
        state = jax.tree_util.tree_map(lambda a: a[jnp.asarray(take)], batch.state)
        self.member_params = jax.tree_util.tree_map(lambda a: a[jnp.asarray(take)],
                                                    batch.params)

        # tables with head room, never grown inside the rollout
        pos = np.asarray(state.position)
        probe = member_lists(self.spec, pos, list(range(batch.n)))
        k0 = max(int(nl.idx.shape[1]) for nl in probe)
        c0 = max(int(nl.cell_list_capacity) for nl in probe)
        lists = member_lists(self.spec, pos, list(range(batch.n)),
                             min_capacity=int(math.ceil(k0 * capacity_factor)),
                             min_cell_capacity=int(math.ceil(c0 * capacity_factor)))
        nbrs = stack_lists(lists, pos.shape[1], self.spec.skin)
        n_pair = 0
        for i in range(batch.n):
            h = float(batch.params.h_over_dr[i]) * self.config.dr
            n_pair = max(n_pair, count_pairs(np.asarray(lists[i].idx), pos[i], K.SUPPORT * h))
        self.pair_capacity = min(int(math.ceil(n_pair * capacity_factor)) + 2,
                                 int(nbrs.idx.shape[-1]))
        self.solids = None  # the experiments' walls differ: one table over all rows
        self._build_step(segment_length, inner_checkpoint)

        batched = jax.vmap(self.trajectory, in_axes=(0, 0, 0), axis_name=MEMBERS)
        if self.devices is None:
            self.sharding = None
            self._batched = batched
        else:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

            mesh = Mesh(np.asarray(self.devices), ("batch",))
            self.sharding = NamedSharding(mesh, P("batch"))
            # check_vma=False: as in `Ensemble`, lax.custom_linear_solve fails the varying-axes
            # check on its closed-over operator; every value here is per member
            self._batched = jax.shard_map(batched, mesh=mesh, in_specs=P("batch"),
                                          out_specs=P("batch"), check_vma=False)
            state = jax.device_put(state, self.sharding)
            nbrs = jax.device_put(nbrs, self.sharding)
            self.member_params = jax.device_put(self.member_params, self.sharding)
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
        (bx, bw), info = self._batched(self.params_of(params), state, nbrs)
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
