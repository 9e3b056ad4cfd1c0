"""Programmatic scenes used by the tests and as the building blocks of the declarative cases:
a still-water tank and a column collapse on a flat dry bed (Martin & Moyce 1952).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from . import _geometry as geo
from . import _kernels as K
from ._neighbors import NeighborSpec
from ._schemes import get_scheme
from ._state import Kind, Params
from ._step import SceneConfig, initial_state, scene_config
from ._results import CaseError
from . import _reading


class GeometryWarning(UserWarning):
    """A case quantity that the particle lattice cannot represent exactly."""


@dataclasses.dataclass
class Scene:
    """Everything needed to start a run."""

    config: SceneConfig
    spec: NeighborSpec
    geometry: geo.Geometry
    params: Params
    state: object
    info: dict = dataclasses.field(default_factory=dict)  # case name and named geometry


def list_cutoff(params: Params, config: SceneConfig) -> float:
    """Neighbour-list cutoff: the kernel support plus twice the largest step displacement."""
    dr = config.dr
    return K.SUPPORT * float(params.h_over_dr) * dr + 2.0 * config.max_step_displacement * dr


def park_lattice(geometry: geo.Geometry, params: Params, config: SceneConfig):
    """A parking lattice below the scene with one slot per fluid particle: where fluid that
    leaves through an open end or out of the box is put (decisions.md D12)."""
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
                        r_cutoff=float(r_cut), skin=float(config.skin * dr),
                        fluid_rows=fluid_rows(geometry.kind))


def fluid_rows(kind):
    """The fluid count when the particles are ordered fluid first, else None (all rows)."""
    fluid = np.asarray(kind) == int(Kind.FLUID)
    n = int(np.sum(fluid))
    return n if bool(np.all(fluid[:n])) else None


def case_params(case, depth: float, dtype):
    """`Params` of a case's [physics], with u_ref = sqrt(g·depth) (1 without gravity) and
    gate_speed = geometry.gate.speed where the case has a gate (a parameter described with the
    gate, decisions.md D10); a bad value is a `CaseError` naming the case file."""

    phys = dict(case["physics"])
    gate = case["geometry"].get("gate")
    if gate:
        phys["gate_speed"] = gate["speed"]
    try:
        return Params.create(u_ref=math.sqrt(phys["g"] * depth) if phys["g"] > 0 else 1.0,
                             dtype=dtype, **phys)
    except (TypeError, ValueError) as e:
        raise CaseError(f"{case.path}: [physics]: {e}") from None


def _params(params, depth, dtype, **over):
    if params is None:
        params = Params.create(u_ref=math.sqrt(9.81 * depth), **over)
    return params.astype(dtype)


def still_tank(length=1.0, depth=0.5, dr=0.02, wall_height=None, params=None,
               reference_density="lattice", **config_kw):
    """Water at rest, `depth` deep, in an open-top tank of the given length.

    It runs the default scheme like every scene (`config_kw` may name another scheme or
    override its stages, `scene_config`).
    """
    config = scene_config(dr, **config_kw)
    params = _params(params, depth, config.jdtype)
    wall_height = depth * 1.2 if wall_height is None else wall_height
    poly = geo.tank(length, wall_height, dr)
    geo.check_size(length * depth, geo.polyline_length(poly), dr)
    fluid = geo.lattice_block(0.0, length, 0.0, depth, dr)
    g = geo.build([poly], geo.clear_of_walls(fluid, [poly], dr), dr)
    spec = neighbor_spec(g, params, config, headroom=0.5 * depth)
    return Scene(config, spec, g, params,
                 initial_state(g, params, config, reference_density=reference_density))


def column_collapse(a=0.1, height_ratio=2.0, tank_length=None, dr=0.005, params=None,
                    **config_kw):
    """A column a wide and height_ratio·a high against the left wall of a dry flat tank."""
    config = scene_config(dr, **config_kw)
    height = height_ratio * a
    params = _params(params, height, config.jdtype)
    tank_length = 8.0 * a if tank_length is None else tank_length
    poly = geo.tank(tank_length, 1.2 * height, dr)
    geo.check_size(a * height, geo.polyline_length(poly), dr)
    fluid = geo.lattice_block(0.0, a, 0.0, height, dr)
    g = geo.build([poly], geo.clear_of_walls(fluid, [poly], dr), dr)
    spec = neighbor_spec(g, params, config, headroom=2.0 * height)
    return Scene(config, spec, g, params, initial_state(g, params, config))


def front_position(state, dr, h=None) -> float:
    """The surge front of a state (m, `_reading.front`); `h` default 1.2 dr."""

    x = np.asarray(state.position)
    live = (np.asarray(state.kind) == 0) & np.asarray(state.active)
    return _reading.front(x[live], dr, 1.2 * dr if h is None else h)


def _gate_polyline(case, bed):
    """The gate of a case (`geo.gate_polyline`), checked to stand on a flat stretch of floor."""

    g, dr = case["geometry"], case.dr
    x0 = g["gate"]["x"]
    x1 = x0 + geo.GATE_LAYERS * dr
    if x1 >= g["x_end"]:
        raise CaseError(f"{case.path}: geometry.gate.x = {x0}: the gate ({geo.GATE_LAYERS} dr = "
                        f"{x1 - x0:g} m thick) must end before geometry.x_end = {g['x_end']}")
    if g["walls"] == "lattice":
        on = g["x_start"] + round((x0 - g["x_start"]) / dr) * dr
        if abs(on - x0) > 1e-9 * max(1.0, abs(x0)):
            raise CaseError(f"{case.path}: geometry.gate.x = {x0} is not on the lattice of "
                            f"geometry.walls = 'lattice' (x_start + n dr); nearest: {on:g}")
    xs = np.linspace(x0 - dr, x1 + dr, 16)
    if np.any(np.abs(bed_elevation(bed, xs)) > 1e-12):
        raise CaseError(f"{case.path}: geometry.gate at x = [{x0}, {x1:g}] must stand on the "
                        "flat floor y = 0 (a bed feature is under it)")
    return geo.gate_polyline(x0, g["gate"]["height"], dr)


def bed_polyline(case):
    """The channel's solid boundary (solid on the right) from the [geometry] of a case."""

    g = case["geometry"]
    x0, x1, top = g["x_start"], g["x_end"], g["wall_height"]
    pieces = []
    for k, f in enumerate(g["bed"]):
        where = f"{case.path}: geometry.bed[{k}]"
        if f["shape"] == "triangle":
            if not (f["base"] > 0 and f["height"] > 0):
                raise CaseError(f"{where}: base = {f['base']}, height = {f['height']}: both "
                                "must be > 0")
            pts = [(f["toe"], 0.0), (f["toe"] + 0.5 * f["base"], f["height"]),
                   (f["toe"] + f["base"], 0.0)]
        elif f["shape"] == "rectangle":
            if not (f["x1"] > f["x0"] and f["height"] > 0):
                raise CaseError(f"{where}: x0 = {f['x0']}, x1 = {f['x1']}, height = "
                                f"{f['height']}: need x1 > x0 and height > 0")
            pts = [(f["x0"], 0.0), (f["x0"], f["height"]), (f["x1"], f["height"]),
                   (f["x1"], 0.0)]
        else:
            try:
                pts = [(float(a), float(b)) for a, b in f["points"]]
            except (TypeError, ValueError):
                raise CaseError(f"{where}.points = {f['points']!r}: expected [[x, y], ...] "
                                "numbers") from None
            xs = [p[0] for p in pts]
            if len(pts) < 2 or any(b <= a for a, b in zip(xs, xs[1:])):
                raise CaseError(f"{where}.points: x must be strictly increasing (the bed is a "
                                f"function of x), got x = {xs}")
        if pts[0][0] < x0 or pts[-1][0] > x1:
            raise CaseError(f"{where} spans x = [{pts[0][0]}, {pts[-1][0]}]: it must lie "
                            f"inside the channel [{x0}, {x1}]")
        if any(not 0 <= p[1] < top for p in pts):
            raise CaseError(f"{where}: bed elevations must lie in [0, wall_height = {top})")
        pieces.append(pts)
    pieces.sort(key=lambda p: p[0][0])
    for a, b in zip(pieces, pieces[1:]):
        if b[0][0] < a[-1][0]:
            raise CaseError(f"{case.path}: geometry.bed features overlap at x = "
                            f"[{b[0][0]}, {a[-1][0]}]")
    pts = [(x0, top)]
    if not pieces or pieces[0][0][0] > x0:
        pts.append((x0, 0.0))  # else the back wall comes down onto the first feature
    for p in pieces:
        pts.extend(p)
    if pts[-1][0] < x1:
        pts.append((x1, 0.0))
    if g["closed_end"]:
        pts.append((x1, top))
    out = [pts[0]]
    for p in pts[1:]:  # drop repeated vertices (a feature starting on the floor)
        if abs(p[0] - out[-1][0]) > 1e-12 or abs(p[1] - out[-1][1]) > 1e-12:
            out.append(p)
    return np.array(out, dtype=float)


def bed_elevation(polyline, x, xp=np):
    """Bed elevation at x from a channel polyline (the highest solid surface below the water:
    on a vertical face, its top). `xp` = numpy (host) or jax.numpy (traced: the bed a
    calibration rollout adds to its levels, `_rollout.scene_bed`); the same formula."""
    poly = np.asarray(polyline, float)
    inner = poly[1:-1] if len(poly) > 2 else poly
    x = xp.asarray(x) if xp is not np else np.asarray(x, float)
    xs, ys = inner[:, 0], inner[:, 1]
    out = xp.zeros_like(x)
    for a, b, ya, yb in zip(xs[:-1], xs[1:], ys[:-1], ys[1:]):
        if b > a:
            inside = (x >= a) & (x <= b)
            out = xp.where(inside, xp.maximum(out, ya + (yb - ya) * (x - a) / (b - a)), out)
        else:  # vertical face
            out = xp.where(xp.abs(x - a) < 1e-12, xp.maximum(out, max(ya, yb)), out)
    return out


def _guard_polyline(case, bed):
    """`SceneConfig.bed_polyline` of a channel: its bed surface between the end walls (a
    function of x), the back-wall face and the end-wall face (None for an open end); where the
    bed is not a function of x (a rectangular obstacle's vertical faces), the floor y = 0."""

    g = case["geometry"]
    pts = [(float(a), float(b)) for a, b in bed if g["x_start"] < a < g["x_end"]]
    pts = [(g["x_start"], float(bed_elevation(bed, np.array([g["x_start"] + 1e-12]))[0]))] + pts
    pts.append((g["x_end"], float(bed_elevation(bed, np.array([g["x_end"] - 1e-12]))[0])))
    xs = [p[0] for p in pts]
    if any(b <= a for a, b in zip(xs, xs[1:])):
        # a rectangular obstacle (vertical faces): the guard keeps the floor and the end walls
        # and leaves the obstacle to the wall guard
        xs, pts = [g["x_start"], g["x_end"]], [(g["x_start"], 0.0), (g["x_end"], 0.0)]
    return (tuple(xs), tuple(p[1] for p in pts), float(g["x_start"]),
            float(g["x_end"]) if g["closed_end"] else None)


def _packed(fluid, blocks, bed, dr, h_over_dr):
    """`geo.pack` of a channel's fluid: the ghosts that hold the free surface are each block's
    lattice continued 3 rows above its level and 3 columns beyond its ends, clear of the walls
    and of the water."""
    from scipy.spatial import cKDTree

    ghosts = []
    for f in blocks:
        gh, _ = geo.fill_block(f["x0"] - 3 * dr, f["x1"] + 3 * dr, f["level"] + 3 * dr, dr)
        ghosts.append(geo.clear_of_walls(gh, [bed], dr))
    ghosts = np.concatenate(ghosts)
    near, _ = cKDTree(fluid).query(ghosts)
    ghosts = ghosts[near > 0.75 * dr]
    solid = geo.build([bed], fluid[:0], dr).position  # the walls and dummies of the scene
    return geo.pack(fluid, solid, ghosts, [bed], dr, h_over_dr=h_over_dr)


def channel_scene(case) -> Scene:
    """The `Scene` of a declarative case (see `cases/defaults.toml`)."""

    g, dr = case["geometry"], case.dr
    bed = bed_polyline(case)
    blocks = sorted(g["fluid"], key=lambda f: f["x0"])
    for a, b in zip(blocks, blocks[1:]):
        if b["x0"] < a["x1"] - 1e-12:
            raise CaseError(f"{case.path}: geometry.fluid blocks overlap at x = "
                            f"[{b['x0']}, {a['x1']}]")
    walls = geo.polyline_length(bed) + (2.0 * g["gate"]["height"] if g["gate"] else 0.0)
    try:  # before any lattice is allocated (a tiny dr would not fit in memory)
        geo.check_size(sum((f["x1"] - f["x0"]) * f["level"] for f in g["fluid"]), walls, dr,
                       "resolution.dr")
    except ValueError as e:
        raise CaseError(f"{case.path}: {e}") from None
    pts, lattice = [], g["walls"] == "lattice"
    gate = _gate_polyline(case, bed) if g["gate"] else None
    removed = 0
    for k, f in enumerate(g["fluid"]):
        where = f"{case.path}: geometry.fluid[{k}]"
        for r, feat in enumerate(g["bed"]):
            if (feat["shape"] == "rectangle" and feat["x0"] < f["x1"] and feat["x1"] > f["x0"]
                    and f["level"] > 0):
                raise CaseError(f"{where} overlaps the obstacle geometry.bed[{r}] (x = "
                                f"[{feat['x0']}, {feat['x1']}]): fluid blocks may not contain "
                                "a rectangular obstacle")
        x0 = f["x0"]
        if lattice:  # the block's columns on the walls' lattice, which starts at x_start
            x0 = g["x_start"] + round((f["x0"] - g["x_start"]) / dr) * dr
            if abs(x0 - f["x0"]) > 0.1 * dr:
                warnings.warn(f"{where}: x0 = {f['x0']:g} m is not on the lattice of "
                              f"geometry.walls = 'lattice' (x_start + n dr); its columns start "
                              f"at {x0:g} m", GeometryWarning, stacklevel=3)
        try:
            block, (width, depth) = geo.fill_block(x0, x0 + f["x1"] - f["x0"], f["level"], dr)
        except ValueError as e:
            raise CaseError(f"{where}: {e}") from None
        for name, want, got in (("level", f["level"], depth), ("x1 - x0", f["x1"] - f["x0"],
                                                                width)):
            if abs(got - want) > 0.1 * dr:
                warnings.warn(f"{where}: {name} = {want:g} m is {want / dr:.2f} dr; the "
                              f"particles (spacing dr = {dr:g} m, mass rho0 dr^2) represent "
                              f"{got:g} m. Choose dr = {name} / n to represent it exactly.",
                              GeometryWarning, stacklevel=3)
        # lattice walls: every lattice site on the fluid side is water (the walls hold the rest)
        kept = geo.clear_of_walls(block, [bed], dr, clearance=0.0 if lattice else 0.5)
        if gate is not None:  # the gate's own clearance is that of fitted walls, dr/2
            n_kept = len(kept)
            kept = geo.clear_of_walls(kept, [gate], dr)
            removed += n_kept - len(kept)
        if len(kept) == 0:
            raise CaseError(f"{where} lies entirely inside the bed: no fluid particle fits")
        pts.append(kept)
    fluid, packing = np.concatenate(pts), None
    if g["pack"]:
        fluid, packing = _packed(fluid, g["fluid"], bed, dr, float(case["physics"]["h_over_dr"]))
    if lattice:
        geom = geo.build([bed], fluid, dr, walls="lattice", origin=(g["x_start"], 0.0),
                         x_range=None if g["closed_end"] else (-np.inf, g["x_end"]))
    else:
        geom = geo.build([bed], fluid, dr)
    solver = dict(case["solver"])  # wall_friction already on where C_f > 0 (`_cases`)
    stages = dict(case["scheme"])
    try:
        solver["scheme"] = get_scheme(stages.pop("name"), **stages)
    except ValueError as e:
        raise CaseError(f"{case.path}: [scheme]: {e}") from None
    if solver["scheme"].bed_guard:
        solver["bed_polyline"] = _guard_polyline(case, bed)
    if gate is not None:
        if removed:
            warnings.warn(f"{case.path}: geometry.gate: {removed} fluid particles of the blocks "
                          f"lie where the gate stands ({geo.GATE_LAYERS} dr = "
                          f"{geo.GATE_LAYERS * dr:g} m from x = {g['gate']['x']:g}) and are not "
                          "filled", GeometryWarning, stacklevel=2)
        geom = geo.add_body(geom, gate)
        gg = g["gate"]
        solver["gate"] = (tuple(int(i) for i in np.nonzero(geom.moving)[0]), gg["lift"])
    depth = max(f["level"] for f in g["fluid"])
    try:
        probe = SceneConfig(dr=dr, **solver)
    except ValueError as e:
        raise CaseError(f"{case.path}: [solver]: {e}") from None
    params = case_params(case, depth, probe.jdtype)
    # every channel has a parking lattice: fluid that leaves the box (out of an open end, or
    # spray over the headroom of an open-topped tank) is removed, counted and warned about
    # instead of stopping the run (decisions.md D12)
    config = SceneConfig(dr=dr, open_end_x=None if g["closed_end"] else g["x_end"],
                         park=park_lattice(geom, params, probe), **solver)
    headroom = depth
    if gate is not None:  # the box holds the gate where it stops
        headroom = max(depth, g["gate"]["height"] + g["gate"]["lift"]
                       - float(geom.position[:, 1].max()))
    spec = neighbor_spec(geom, params, config, headroom=headroom)
    info = dict(case=case.name, geometry=g, bed=bed, packing=packing)
    if gate is not None:
        info["gate"] = dict(polyline=gate, thickness=geo.GATE_LAYERS * dr,
                            fluid_not_filled=removed, t_stop=g["gate"]["lift"]
                            / g["gate"]["speed"])
    return Scene(config, spec, geom, params, initial_state(geom, params, config), info=info)
