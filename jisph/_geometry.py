"""Geometry builders: solid boundaries as polylines with a wall line and two dummy lines, and
fluid filled on a lattice clear of the walls. Host-side numpy; the result is a `Geometry`.

A solid boundary is a polyline with the solid on its right-hand side (walking along it). The
physical wall surface is the polyline itself; particle layer k (k = 0 wall, 1-2 dummies) is the
polyline offset by (k + ½)·dr into the solid, resampled at spacing ≈ dr. Where the offsets of
two segments diverge (a corner convex towards the solid, e.g. the tank's inner corner or the
toe of a hump) they are extended to their intersection; where they cross (the crest of a
hump, the top corners of an obstacle) they are cut at it. These mitre joins give a rectangular
corner the same particles as a lattice; only turns sharper than 100° get an arc. Fluid particles sit
at ((i + ½) dr, (j + ½) dr) cell centres, at least dr/2 from every wall surface, so a flat bed
at y = 0 has its wall line at y = −dr/2 and its first fluid row at y = +dr/2.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Optional

import numpy as np
from ._state import Kind
from . import _kernels as K

N_LAYERS = 3  # one wall line + two dummy lines

# Memory of a run per particle: the peak resident memory of still-tank runs (CPU, float64,
# the default scheme, a few steps) grows by 6.7 kB per particle from 82,658 to 325,298
# particles (1.37 -> 3.01 GB; 4.8 kB/particle from 21,338 to 82,658).
BYTES_PER_PARTICLE = 7_000
MAX_PARTICLES = 2**31 - 1  # particle indices are int32 (neighbour lists, pair tables)


def machine_memory() -> Optional[int]:
    """Physical memory of this machine in bytes (``os.sysconf``), or None where unknown."""
    try:
        n = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return int(n) if n > 0 else None


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB"):
        if n < 1024 or unit == "ZiB":
            return f"{n:.3g} {unit}"
        n /= 1024


def check_size(fluid_area: float, wall_length: float, dr: float, what: str = "dr",
               memory: Optional[int] = None) -> int:
    """Refuse, before anything is allocated, a resolution whose particles would not fit.

    The count is estimated from the extent: ``fluid_area / dr²`` fluid particles and
    ``N_LAYERS · wall_length / dr`` wall and dummy particles (`wall_length`: the solid
    polylines' total length). It must stay below `MAX_PARTICLES` and its memory
    (`BYTES_PER_PARTICLE` each) below the machine's (`machine_memory`, or `memory`).
    Returns the estimate; raises ValueError naming `what` = dr, the count, the memory it would
    take and the coarsest dr that fits.
    """
    n_fluid = fluid_area / dr / dr  # not / dr**2: that underflows to 0 for dr < 1e-162
    n_wall = N_LAYERS * wall_length / dr
    n = n_fluid + n_wall
    memory = machine_memory() if memory is None else memory
    cap = MAX_PARTICLES if memory is None else min(MAX_PARTICLES, memory / BYTES_PER_PARTICLE)
    if not n > cap:
        return int(n)
    a, b = fluid_area, N_LAYERS * wall_length  # n(dr) = a / dr² + b / dr = cap
    dr_min = (b + math.sqrt(b * b + 4 * a * cap)) / (2 * cap)
    need = n * BYTES_PER_PARTICLE
    limit = (f"{_bytes(need)} of memory at about {BYTES_PER_PARTICLE // 1000} kB each; this "
             f"machine has {_bytes(memory)}" if memory is not None and need > memory else
             f"more than the {MAX_PARTICLES} particles that int32 indices count "
             f"({_bytes(need)} of memory)")
    raise ValueError(f"{what} = {dr:g}: about {n:.3g} particles ({n_fluid:.3g} fluid, "
                     f"{n_wall:.3g} wall and dummy), which would take {limit}; allowed: "
                     f"{what} >= {dr_min:.3g} m for this geometry")


def polyline_length(poly) -> float:
    """Total length of a polyline ``[K, 2]``."""
    return float(np.sum(np.hypot(*np.diff(np.asarray(poly, float), axis=0).T)))


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Particles of a scene before they become a `ParticleState`.

    Attributes:
      position: ``[N, 2]``; fluid first, then wall, then dummy particles.
      kind: ``[N]`` `Kind` values.
      mirror: ``[N]`` index of the wall particle a dummy copies (own index otherwise).
      normal: ``[N, 2]`` unit normal into the solid for wall/dummy particles, zero for fluid.
      dr: initial spacing.
      polylines: the solid boundaries (each ``[P, 2]``), for drawing and level measurement.
    """

    position: np.ndarray
    kind: np.ndarray
    mirror: np.ndarray
    normal: np.ndarray
    dr: float
    polylines: tuple
    moving: Optional[np.ndarray] = None  # [N] bool: the particles of a moving body (a gate)

    @property
    def n_fluid(self) -> int:
        return int(np.sum(self.kind == 0))


def _right_normals(p):
    d = np.diff(p, axis=0)
    length = np.linalg.norm(d, axis=1)
    if np.any(length <= 0):
        k = int(np.argmin(length))
        raise ValueError(f"polyline has a zero-length segment at vertex {k}: {p[k].tolist()}")
    d = d / length[:, None]
    return d, np.stack([d[:, 1], -d[:, 0]], axis=1)


def offset_path(poly, d, dr, max_miter_turn_deg=100.0):
    """Offset of a polyline by distance d to its right, resampled at spacing ≈ dr.

    Joins are mitred (the offsets of two segments extended or cut to their intersection),
    which keeps rectangular corners lattice-like; turns sharper than `max_miter_turn_deg`
    towards the fluid get an arc instead. Each piece (segment or arc) is resampled on its own,
    so the joints themselves are particles and straight walls keep spacing dr.

    Returns ``(points[P, 2], normals[P, 2])`` with the unit normal pointing into the solid.
    """
    p = np.asarray(poly, dtype=np.float64)
    dirs, nrm = _right_normals(p)
    ns = len(dirs)
    starts, ends, arcs = [None] * ns, [None] * ns, [None] * ns
    starts[0] = p[0] + d * nrm[0]
    ends[-1] = p[-1] + d * nrm[-1]
    limit = np.cos(np.radians(max_miter_turn_deg) / 2)
    for k in range(1, ns):
        a, b = nrm[k - 1], nrm[k]
        bis = a + b
        nb_ = np.linalg.norm(bis)
        cos_half = nb_ / 2.0
        cross = dirs[k - 1, 0] * dirs[k, 1] - dirs[k - 1, 1] * dirs[k, 0]
        if cos_half >= limit or cross < 0:
            j = p[k] + d * (bis / nb_) / cos_half if nb_ > 1e-12 else p[k] + d * a
            ends[k - 1] = starts[k] = j
        else:  # sharp left turn: arc around the vertex
            ang0, ang1 = np.arctan2(a[1], a[0]), np.arctan2(b[1], b[0])
            while ang1 > ang0:
                ang1 -= 2 * np.pi
            t = np.linspace(ang0, ang1, 64)
            rad = np.stack([np.cos(t), np.sin(t)], axis=1)
            arc = p[k] + d * rad
            ends[k - 1], starts[k] = arc[0], arc[-1]
            arcs[k] = (arc, rad)
    pieces = []
    for k in range(ns):
        if arcs[k] is not None:
            pieces.append(arcs[k])
        if np.dot(ends[k] - starts[k], dirs[k]) > 1e-12:  # a piece cut away by two mitres
            pieces.append((np.stack([starts[k], ends[k]]), np.stack([nrm[k], nrm[k]])))
    pts, nrms = [], []

    def sample(q, n, si):
        seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        pts.extend(np.stack([np.interp(si, s, q[:, 0]), np.interp(si, s, q[:, 1])], 1))
        nn = np.stack([np.interp(si, s, n[:, 0]), np.interp(si, s, n[:, 1])], 1)
        nrms.extend(nn / np.linalg.norm(nn, axis=1, keepdims=True))
        return s[-1]

    for i, (q, n) in enumerate(pieces):
        length = float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1)))
        first, last = i == 0, i == len(pieces) - 1
        if first and not last and len(pieces) > 1:
            # open start: exact spacing dr measured back from the first joint
            si = length - np.arange(int(np.floor(length / dr + 1e-9)) + 1) * dr
            sample(q, n, si[::-1])
        elif last and not first:
            # open end: exact spacing dr from the last joint (the joint itself is already in)
            sample(q, n, np.arange(1, int(np.floor(length / dr + 1e-9)) + 1) * dr)
        else:
            m = max(1, int(round(length / dr)))
            start = 0 if first else 1
            sample(q, n, np.arange(start, m + 1) * length / m)
    return np.array(pts), np.array(nrms)


def wall_layers(poly, dr, n_layers: int = N_LAYERS):
    """Wall line + dummy lines along one polyline (solid on its right).

    Returns ``(position[M, 2], layer[M], normal[M, 2])``.
    """
    out_p, out_l, out_n = [], [], []
    for k in range(n_layers):
        d = (k + 0.5) * dr
        q, n = offset_path(poly, d, dr)
        out_p.append(q)
        out_n.append(n)
        out_l.append(np.full(len(q), k))
    return np.concatenate(out_p), np.concatenate(out_l), np.concatenate(out_n)


def segment_distance(points, poly, return_segment: bool = False):
    """Distance from points ``[M, 2]`` to a polyline, and the side (+1 left = fluid, −1 right);
    with `return_segment`, also the index of each point's nearest segment."""
    p = np.asarray(poly, dtype=np.float64)
    a, b = p[:-1], p[1:]
    ab = b - a
    ap = points[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], -1) / np.sum(ab * ab, -1)[None], 0.0, 1.0)
    foot = a[None] + t[..., None] * ab[None]
    dist = np.linalg.norm(points[:, None, :] - foot, axis=-1)
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    # side from the nearest segment (at a tie, e.g. a shared vertex, the first of them)
    cross = ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]
    side = np.where(cross >= 0, 1.0, -1.0)
    if return_segment:
        return dist[rows, k], side, k
    return dist[rows, k], side


def lattice_block(x0, x1, y0, y1, dr):
    """Cell-centre lattice filling [x0, x1] × [y0, y1] (dr/2 from each edge)."""
    nx = int(round((x1 - x0) / dr))
    ny = int(round((y1 - y0) / dr))
    if nx < 1 or ny < 1:
        raise ValueError(
            f"fluid block [{x0}, {x1}] x [{y0}, {y1}] is smaller than one spacing dr = {dr}")
    x = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    y = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    xx, yy = np.meshgrid(x, y, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def fill_block(x0, x1, level, dr):
    """Fluid at spacing exactly dr (every particle has mass ρ0 dr²): round((x1−x0)/dr) columns
    from x0 and round(level/dr) rows from the floor y = 0, at cell centres.

    Returns ``(points, (width, depth))`` with the width and depth the particles represent,
    which differ from the requested ones by less than dr/2 when they are not multiples of dr.
    """
    nx, ny = int(round((x1 - x0) / dr)), int(round(level / dr))
    if nx < 1 or ny < 1:
        raise ValueError(f"fluid block [{x0}, {x1}] x [0, {level}] is smaller than one "
                         f"spacing dr = {dr}")
    xx, yy = np.meshgrid(x0 + (np.arange(nx) + 0.5) * dr, (np.arange(ny) + 0.5) * dr,
                         indexing="ij")
    return np.stack([xx.ravel(), yy.ravel()], axis=1), (nx * dr, ny * dr)


def clear_of_walls(points, polylines, dr, clearance=0.5):
    """Keep the points on the fluid side of every polyline and at least clearance·dr from it."""
    keep = np.ones(len(points), dtype=bool)
    for poly in polylines:
        dist, side = segment_distance(points, poly)
        keep &= (side > 0) & (dist >= clearance * dr * (1 - 1e-9))
    return points[keep]


def lattice_walls(poly, dr, origin, x_range=None, n_layers: int = N_LAYERS):
    """Wall line + dummy lines of one polyline on the fluid's own lattice (a staircase).

    The lattice is the cell centres ``origin + ((i + ½) dr, (j + ½) dr)``. A lattice site on the
    solid side of the polyline is solid; its layer is its Chebyshev distance (in sites) to the
    nearest site on the fluid side, minus one: layer 0 (the wall line) touches the fluid side,
    also diagonally, and layers 1-2 are the dummies. Sites farther in are dropped, and so are
    sites above the polyline's highest point and outside ``x_range`` (an open end). Along rows
    and columns of the lattice this gives the particles of `wall_layers`; along a slope it gives
    a staircase whose fluid side is the fluid lattice continued, so a fluid particle next to the
    bed sees a complete, regular kernel support (no gaps). The normal of each site is that of
    its nearest polyline segment (into the solid).

    Returns ``(position[M, 2], layer[M], normal[M, 2])``.
    """
    p = np.asarray(poly, dtype=np.float64)
    ox, oy = float(origin[0]), float(origin[1])
    pad = (n_layers + 1) * dr
    lo, hi = p.min(axis=0) - pad, p.max(axis=0) + pad
    i0, i1 = int(np.floor((lo[0] - ox) / dr)), int(np.ceil((hi[0] - ox) / dr))
    j0, j1 = int(np.floor((lo[1] - oy) / dr)), int(np.ceil((hi[1] - oy) / dr))
    xs = ox + (np.arange(i0, i1) + 0.5) * dr
    ys = oy + (np.arange(j0, j1) + 0.5) * dr
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    sites = np.stack([xx.ravel(), yy.ravel()], axis=1)
    _, side = segment_distance(sites, p)
    fluid_side = (side > 0).reshape(xx.shape)
    reach = fluid_side.copy()
    layer = np.full(xx.shape, -1)
    for k in range(n_layers):
        grown = reach.copy()
        grown[1:] |= reach[:-1]
        grown[:-1] |= reach[1:]
        g2 = grown.copy()
        g2[:, 1:] |= grown[:, :-1]
        g2[:, :-1] |= grown[:, 1:]
        layer[g2 & ~reach] = k
        reach = g2
    layer = layer.ravel()
    keep = (layer >= 0) & (sites[:, 1] <= p[:, 1].max() + 1e-9 * dr)
    if x_range is not None:
        keep &= (sites[:, 0] >= x_range[0] - 1e-9 * dr) & (sites[:, 0] <= x_range[1] + 1e-9 * dr)
    sites, layer = sites[keep], layer[keep]
    _, _, nearest = segment_distance(sites, p, return_segment=True)
    normal = _right_normals(p)[1][nearest]  # the nearest segment's normal, into the solid
    order = np.argsort(layer, kind="stable")
    return sites[order], layer[order], normal[order]


def build(polylines, fluid_points, dr, walls: str = "fitted", origin=(0.0, 0.0),
          x_range=None) -> Geometry:
    """Assemble fluid and solid particles.

    Args:
      polylines: list of ``[P, 2]`` solid boundaries, solid on the right.
      fluid_points: ``[F, 2]`` fluid positions (already clear of walls).
      dr: spacing.
      walls: "fitted" (`wall_layers`: lines parallel to each segment) or "lattice"
        (`lattice_walls`: the fluid lattice with cell centres at ``origin + (i + ½, j + ½) dr``
        continued into the solid, limited to ``x_range``).
    """

    if walls not in ("fitted", "lattice"):
        raise ValueError(f"walls = {walls!r}: expected 'fitted' or 'lattice'")
    polylines = tuple(np.asarray(p, dtype=np.float64) for p in polylines)
    sp, sl, sn = [], [], []
    for poly in polylines:
        if walls == "fitted":
            p, lay, n = wall_layers(poly, dr)
        else:
            p, lay, n = lattice_walls(poly, dr, origin, x_range)
        sp.append(p)
        sl.append(lay)
        sn.append(n)
    sp = np.concatenate(sp) if sp else np.zeros((0, 2))
    sl = np.concatenate(sl) if sl else np.zeros((0,), int)
    sn = np.concatenate(sn) if sn else np.zeros((0, 2))
    # where boundaries meet (separate polylines), drop solid points that duplicate another
    order = np.argsort(sl, kind="stable")
    sp, sl, sn = sp[order], sl[order], sn[order]
    keep = _thin(sp, 0.5 * dr)
    sp, sl, sn = sp[keep], sl[keep], sn[keep]
    # no solid point may sit on the fluid side of another boundary
    for poly in polylines:
        dist, side = segment_distance(sp, poly)
        ok = (side < 0) | (dist < 1e-9)
        sp, sl, sn = sp[ok], sl[ok], sn[ok]
    walls = sl == 0
    wall_p, wall_n = sp[walls], sn[walls]
    dum_p, dum_n, dum_l = sp[~walls], sn[~walls], sl[~walls]
    fluid = np.asarray(fluid_points, dtype=np.float64).reshape(-1, 2)
    nf, nw = len(fluid), len(wall_p)
    position = np.concatenate([fluid, wall_p, dum_p])
    kind = np.concatenate([np.full(nf, int(Kind.FLUID)), np.full(nw, int(Kind.WALL)),
                           np.full(len(dum_p), int(Kind.DUMMY))])
    normal = np.concatenate([np.zeros((nf, 2)), wall_n, dum_n])
    mirror = np.arange(len(position))
    if len(dum_p):
        # the wall particle along the normal: project back by the layer offset, take the nearest
        foot = dum_p - (dum_l[:, None] * dr) * dum_n
        near = _nearest(foot, wall_p)
        mirror[nf + nw:] = nf + near
    return Geometry(position, kind.astype(np.int32), mirror.astype(np.int32), normal, dr,
                    polylines)


GATE_LAYERS = 2 * N_LAYERS  # a gate is a wall line and two dummy lines on each face


def gate_polyline(x0, height, dr):
    """Surface of a vertical gate with its upstream face at x0, closed on the floor y = 0, up
    to `height`: the faces and the bottom, solid inside (an open-topped loop walked clockwise:
    down the downstream face, along the bottom, up the upstream face). The gate is
    `GATE_LAYERS` dr thick, so each face has its own wall line and two dummy lines, at
    spacing dr, and a fluid particle on one side never reaches the other side's particles.
    Its bottom is dr/2 below the floor, so that its bottom wall line lies on the floor itself:
    standing on the floor with its bottom there, the gate's and the bed's wall lines would
    leave a channel dr high between them, through which water leaks under a closed gate
    (measured: 2 of the 100 particles of a 0.1 m reservoir got under it in 0.25 s with the
    gate closed, tests/test_gate.py)."""
    x1 = x0 + GATE_LAYERS * dr
    y0 = -0.5 * dr
    return np.array([[x1, height], [x1, y0], [x0, y0], [x0, height]])


def add_body(geometry: Geometry, poly) -> Geometry:
    """`geometry` with the wall and dummy lines of a separate solid body (`wall_layers` of the
    polyline `poly`, e.g. a `gate_polyline`) added and marked `moving`. The body's particles
    are kept whole (not thinned against the other boundaries, which the body may touch) and
    its dummies copy its own wall particles; the order stays fluid, walls, dummies."""

    bp, bl, bn = wall_layers(np.asarray(poly, np.float64), geometry.dr)
    kind = geometry.kind
    nf = int(np.sum(kind == Kind.FLUID))
    nw = int(np.sum(kind == Kind.WALL))
    bw, bd = bl == 0, bl > 0
    nbw = int(np.sum(bw))
    position = np.concatenate([geometry.position[:nf + nw], bp[bw], geometry.position[nf + nw:],
                               bp[bd]])
    normal = np.concatenate([geometry.normal[:nf + nw], bn[bw], geometry.normal[nf + nw:],
                             bn[bd]])
    kind_new = np.concatenate([kind[:nf + nw], np.full(nbw, int(Kind.WALL)), kind[nf + nw:],
                               np.full(int(np.sum(bd)), int(Kind.DUMMY))]).astype(np.int32)
    # every mirror points at a fluid or wall particle (index < nf + nw), which do not move
    mirror = geometry.mirror.astype(np.int64)
    mirror = np.concatenate([mirror[:nf + nw], nf + nw + np.arange(nbw), mirror[nf + nw:]])
    foot = bp[bd] - (bl[bd, None] * geometry.dr) * bn[bd]
    mirror = np.concatenate([mirror, nf + nw + _nearest(foot, bp[bw])])
    old_moving = (np.zeros(len(kind), bool) if geometry.moving is None
                  else np.asarray(geometry.moving, bool))
    moving = np.concatenate([old_moving[:nf + nw], np.ones(nbw, bool), old_moving[nf + nw:],
                             np.ones(int(np.sum(bd)), bool)])
    return dataclasses.replace(geometry, position=position, kind=kind_new,
                               mirror=mirror.astype(np.int32), normal=normal, moving=moving)


def _nearest(q, p, chunk=2048):
    out = np.empty(len(q), dtype=np.int64)
    for s in range(0, len(q), chunk):
        d2 = np.sum((q[s:s + chunk, None, :] - p[None]) ** 2, axis=-1)
        out[s:s + chunk] = np.argmin(d2, axis=1)
    return out


def _thin(p, radius, chunk=2048):
    """Greedy removal of points closer than radius to an earlier kept point (order = priority)."""
    keep = np.ones(len(p), dtype=bool)
    if len(p) == 0:
        return keep
    # grid hashing keeps this O(M)
    cell = np.floor(p / radius).astype(np.int64)
    buckets: dict = {}
    for i, c in enumerate(map(tuple, cell)):
        clash = False
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in buckets.get((c[0] + dx, c[1] + dy), ()):
                    if np.sum((p[i] - p[j]) ** 2) < radius * radius:
                        clash = True
                        break
                if clash:
                    break
            if clash:
                break
        if clash:
            keep[i] = False
        else:
            buckets.setdefault(c, []).append(i)
    return keep


def tank(length, wall_height, dr):
    """Polyline of an open-top rectangular tank [0, length] × [0, wall_height]."""
    return np.array([[0.0, wall_height], [0.0, 0.0], [length, 0.0], [length, wall_height]])


def kernel_imbalance(points, others, dr, h):
    """g_i = h Σ_j dr² ∇_i W_ij over `points` and `others` (j ≠ i): zero where particle i sees
    a complete, evenly spaced support; it is what the SPH gradient (6) of a uniform pressure
    leaves at i, in units of that pressure's ρ0-scaled gradient. Returns ``[M, 2]``."""
    from scipy.spatial import cKDTree

    allp = np.concatenate([points, others])
    tree = cKDTree(allp)
    pairs = tree.query_ball_point(points, 2.0 * h, return_sorted=False)
    i = np.repeat(np.arange(len(points)), [len(p) for p in pairs])
    j = np.concatenate([np.asarray(p, dtype=np.int64) for p in pairs]) if len(i) else i
    keep = i != j
    i, j = i[keep], j[keep]
    rij = points[i] - allp[j]
    r = np.linalg.norm(rij, axis=1)
    g = np.zeros_like(points)
    np.add.at(g, i, (dr * dr * h * np.asarray(K.f(r, h)))[:, None] * rij)
    return g


def pack(fluid, solid, ghosts, polylines, dr, h_over_dr=1.2, tol=1e-3, max_iterations=300,
         step=0.2, clearance=0.5):
    """Relax fluid particles that sit unevenly next to the walls (a lattice cut by a sloped or
    curved boundary leaves gaps of up to dr) towards a distribution whose kernel supports are
    complete: g_i = h Σ_j dr² ∇_i W_ij → 0 (`kernel_imbalance`), the particle-packing
    ("pre-processing relaxation") of body-fitted SPH. Walls, dummies and `ghosts` (the fluid
    lattice continued beyond the water, which holds the free surface where it is) stay fixed;
    each iteration moves a particle by −step·dr·g_i, at most 0.1 dr, and keeps it at least
    clearance·dr on the fluid side of every wall. A lattice against walls along its rows and
    columns already has g = 0 and is returned unchanged. What is left after the iterations
    sits at particles held at that clearance (measured over the Ozmen-Cagatay hump, dr =
    0.02: max |g| 0.47 → 0.014 in 300 iterations, 90 % of particles below 0.005).

    Returns ``(points, info)``: info has the iterations and the largest |g| before and after.
    """
    fluid = np.array(fluid, dtype=np.float64)
    fixed = np.concatenate([np.asarray(solid, np.float64).reshape(-1, 2),
                            np.asarray(ghosts, np.float64).reshape(-1, 2)])
    h = h_over_dr * dr
    g = kernel_imbalance(fluid, fixed, dr, h)
    start = float(np.max(np.linalg.norm(g, axis=1))) if len(fluid) else 0.0
    k = 0
    while k < max_iterations and len(fluid):
        size = np.linalg.norm(g, axis=1)
        if size.max() <= tol:
            break
        move = -step * dr * g
        mag = np.linalg.norm(move, axis=1)
        move *= np.minimum(1.0, 0.1 * dr / np.maximum(mag, 1e-300))[:, None]
        trial = fluid + move
        for poly in polylines:
            dist, side = segment_distance(trial, poly)
            bad = (side <= 0) | (dist < clearance * dr * (1 - 1e-9))
            trial[bad] = fluid[bad]
        fluid = trial
        g = kernel_imbalance(fluid, fixed, dr, h)
        k += 1
    end = float(np.max(np.linalg.norm(g, axis=1))) if len(fluid) else 0.0
    return fluid, dict(iterations=k, imbalance_start=start, imbalance_end=end)
