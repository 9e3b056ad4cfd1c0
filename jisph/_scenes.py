"""Programmatic scenes used by the tests and as the building blocks of the declarative cases:
a still-water tank and a column collapse on a flat dry bed (Martin & Moyce 1952).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import _geometry as geo
from . import _kernels as K
from ._neighbors import NeighborSpec
from ._state import Params
from ._step import SceneConfig, initial_state


@dataclasses.dataclass
class Scene:
    """Everything needed to start a run."""

    config: SceneConfig
    spec: NeighborSpec
    geometry: geo.Geometry
    params: Params
    state: object

    def simulation(self, **kwargs):
        from ._simulate import Simulation

        return Simulation(self.config, self.spec, self.state, self.params, **kwargs)


def neighbor_spec(geometry: geo.Geometry, params: Params, config: SceneConfig,
                  headroom: float = 0.0, margin: float | None = None) -> NeighborSpec:
    """Search box around all particles (+ `headroom` above for splashes) and the list cutoff."""
    dr = config.dr
    h = float(params.h_over_dr) * dr
    r_cut = K.SUPPORT * h + 2.0 * config.max_step_displacement * dr
    margin = 2.0 * r_cut if margin is None else margin
    lo = geometry.position.min(axis=0) - margin
    hi = geometry.position.max(axis=0) + margin
    hi[1] += headroom
    return NeighborSpec(origin=tuple(float(v) for v in lo), box=tuple(float(v) for v in hi - lo),
                        r_cutoff=float(r_cut), skin=float(config.skin * dr))


def _params(params, depth, dtype, **over):
    if params is None:
        params = Params.create(u_ref=math.sqrt(9.81 * depth), **over)
    return params.astype(dtype)


def still_tank(length=1.0, depth=0.5, dr=0.02, wall_height=None, params=None,
               reference_density="lattice", **config_kw):
    """Water at rest, `depth` deep, in an open-top tank of the given length."""
    config = SceneConfig(dr=dr, **config_kw)
    params = _params(params, depth, config.jdtype)
    wall_height = depth * 1.2 if wall_height is None else wall_height
    poly = geo.tank(length, wall_height, dr)
    fluid = geo.lattice_block(0.0, length, 0.0, depth, dr)
    g = geo.build([poly], geo.clear_of_walls(fluid, [poly], dr), dr)
    spec = neighbor_spec(g, params, config, headroom=0.5 * depth)
    return Scene(config, spec, g, params,
                 initial_state(g, params, config, reference_density=reference_density))


def column_collapse(a=0.1, height_ratio=2.0, tank_length=None, dr=0.005, params=None,
                    **config_kw):
    """A column a wide and height_ratio·a high against the left wall of a dry flat tank."""
    config = SceneConfig(dr=dr, **config_kw)
    height = height_ratio * a
    params = _params(params, height, config.jdtype)
    tank_length = 8.0 * a if tank_length is None else tank_length
    poly = geo.tank(tank_length, 1.2 * height, dr)
    fluid = geo.lattice_block(0.0, a, 0.0, height, dr)
    g = geo.build([poly], geo.clear_of_walls(fluid, [poly], dr), dr)
    spec = neighbor_spec(g, params, config, headroom=2.0 * height)
    return Scene(config, spec, g, params, initial_state(g, params, config))


def front_position(state, dr) -> float:
    """x of the leading fluid particle plus dr/2 (the particle's half cell), from the back wall."""
    x = np.asarray(state.position)
    fluid = np.asarray(state.kind) == 0
    act = np.asarray(state.active)
    return float(np.max(x[fluid & act, 0]) + 0.5 * dr)
