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
    info: dict = dataclasses.field(default_factory=dict)  # case name and named geometry

    def simulation(self, **kwargs):
        from ._simulate import Simulation

        return Simulation(self.config, self.spec, self.state, self.params, **kwargs)


def list_cutoff(params: Params, config: SceneConfig) -> float:
    """Neighbour-list cutoff: the kernel support plus twice the largest step displacement."""
    dr = config.dr
    return K.SUPPORT * float(params.h_over_dr) * dr + 2.0 * config.max_step_displacement * dr


def park_lattice(geometry: geo.Geometry, params: Params, config: SceneConfig):
    """A parking lattice below the scene with one slot per fluid particle (for open ends)."""
    r_cut = list_cutoff(params, config)
    spacing = 1.05 * (r_cut + config.skin * config.dr)
    lo, hi = geometry.position.min(axis=0), geometry.position.max(axis=0)
    columns = max(1, int((hi[0] - lo[0]) / spacing))
    y0 = lo[1] - 2.0 * r_cut
    return (float(lo[0]), float(y0), float(spacing), int(columns))


def neighbor_spec(geometry: geo.Geometry, params: Params, config: SceneConfig,
                  headroom: float = 0.0, margin: float | None = None) -> NeighborSpec:
    """Search box around all particles (+ `headroom` above for splashes, + the parking
    lattice below for open ends) and the list cutoff."""
    dr = config.dr
    r_cut = list_cutoff(params, config)
    margin = 2.0 * r_cut if margin is None else margin
    lo = geometry.position.min(axis=0) - margin
    hi = geometry.position.max(axis=0) + margin
    if config.park is not None:
        x0, y0, spacing, columns = config.park
        rows = int(math.ceil(geometry.n_fluid / columns))
        lo[1] = min(lo[1], y0 - rows * spacing - margin)
    hi[1] += headroom
    return NeighborSpec(origin=tuple(float(v) for v in lo), box=tuple(float(v) for v in hi - lo),
                        r_cutoff=float(r_cut), skin=float(config.skin * dr))


def _params(params, depth, dtype, **over):
    if params is None:
        params = Params.create(u_ref=math.sqrt(9.81 * depth), **over)
    return params.astype(dtype)


def still_tank(length=1.0, depth=0.5, dr=0.02, wall_height=None, params=None,
               reference_density="lattice", **config_kw):
    """Water at rest, `depth` deep, in an open-top tank of the given length.

    Hydrostatics is this scene's whole content, so it uses the exact-projection operator unless
    told otherwise (measured 100x quieter in still water at first; see `SceneConfig`).
    """
    config_kw.setdefault("laplacian", "projection")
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


# Ozmen-Cagatay, Kocaman & Guzel (2014), geometry as reconstructed in CASES.md
OZMEN = dict(
    h0=0.25,  # still-water depth in the reservoir (m), reconstructed
    reservoir=4.65,  # back wall to gate (m), reconstructed
    downstream=4.25,  # gate to the open end (m), reconstructed
    hump_toe=1.4,  # upstream toe of the hump, downstream of the gate (m), reconstructed
    hump_base=1.0,  # symmetric triangle base (m), slopes 0.15, reconstructed
    hump_height=0.075,  # (m), reconstructed; crest at x = 1.9 m (X = 7.6)
    wall_height=0.45,  # back-wall height of the model (m), enough for the run-up
)


def hump_bed(g=OZMEN):
    """Bed polyline (solid below), x from the gate, including the back wall."""
    crest = g["hump_toe"] + 0.5 * g["hump_base"]
    return np.array([
        [-g["reservoir"], g["wall_height"]], [-g["reservoir"], 0.0], [g["hump_toe"], 0.0],
        [crest, g["hump_height"]], [g["hump_toe"] + g["hump_base"], 0.0],
        [g["downstream"], 0.0]])


def ozmen_cagatay_2014(dr=0.02, params=None, geometry=None, **config_kw):
    """Dry-bed dam break over a triangular hump with a free outfall at x = 4.25 m."""
    g = dict(OZMEN, **(geometry or {}))
    probe = SceneConfig(dr=dr, **config_kw)
    params = _params(params, g["h0"], probe.jdtype)
    bed = hump_bed(g)
    fluid = geo.lattice_block(-g["reservoir"], 0.0, 0.0, g["h0"], dr)
    geom = geo.build([bed], geo.clear_of_walls(fluid, [bed], dr), dr)
    park = park_lattice(geom, params, probe)
    config = SceneConfig(dr=dr, open_end_x=g["downstream"], park=park, **config_kw)
    spec = neighbor_spec(geom, params, config, headroom=0.5 * g["h0"])
    return Scene(config, spec, geom, params, initial_state(geom, params, config),
                 info=dict(case="ozmen_cagatay_2014", geometry=g))


def level(state, x_stations, dr, floor=0.0):
    """Water-surface elevation above the channel floor at stations x (host, numpy).

    Method: the highest active fluid particle whose x lies within dr of the station, plus dr/2
    (its half cell); where none lies within dr the bed there is dry and the level is `floor`.
    Accuracy: ±dr/2 on a flat resolved surface (tested), coarser on breaking fronts.
    """
    x = np.asarray(state.position)
    fl = (np.asarray(state.kind) == 0) & np.asarray(state.active)
    px, py = x[fl, 0], x[fl, 1]
    out = np.full(len(x_stations), floor, dtype=float)
    for k, xs in enumerate(np.asarray(x_stations, float)):
        near = np.abs(px - xs) < dr
        if near.any():
            out[k] = py[near].max() + 0.5 * dr
    return out
