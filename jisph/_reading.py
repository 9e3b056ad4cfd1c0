"""One reading of the water level and of the surge front, the same for every case and validator
(decisions.md D7).

Both read the kernel sum of the fluid, φ(x) = Σ_j dr² W(|x − x_j|, h): about 1 inside the
water, falling through 0.5 at the free surface (half a support of particles), and at most
W(0) dr² = 0.32 around a lone droplet (0.49 around two touching ones), so that spray and lone
droplets are never read as water.

    level(x)  the highest y on the vertical through x where φ ≥ 0.5 (linear between the
              points of a dr/4 grid), or the bed where φ < 0.5 all along (dry).
    front     the largest x where the level stands above the bed (columns dr/4 apart).

On a still lattice whose top row is at y_top the level reads the surface at y_top + 0.5 dr to
within 0.05 dr (tests/test_level.py), the same place as the lattice's own surface.
"""

from __future__ import annotations

import math

import numpy as np

from . import _kernels as K

FRACTION = 0.5  # φ at the free surface
GRID = 0.25  # the vertical (and the front's horizontal) grid, in dr


def fraction_columns(xy, xs, y0, ny, dy, dr, h):
    """φ at the points (xs[i], y0[i] + k dy), k < ny: ``[len(xs), ny]`` (host, numpy)."""
    xs = np.asarray(xs, float)
    y0 = np.broadcast_to(np.asarray(y0, float), xs.shape)
    out = np.zeros((xs.size, ny))
    if xy.shape[0] == 0 or xs.size == 0:
        return out
    support = K.SUPPORT * h
    order = np.argsort(xs)
    xs_sorted = xs[order]
    lo = np.searchsorted(xs_sorted, xy[:, 0] - support, side="left")
    hi = np.searchsorted(xs_sorted, xy[:, 0] + support, side="right")
    cnt = hi - lo
    if cnt.sum() == 0:
        return out
    j = np.repeat(np.arange(xy.shape[0]), cnt)
    i = order[np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt,
                                                                     cnt))]
    span = int(math.ceil(support / dy)) + 1
    k0 = np.rint((xy[j, 1] - y0[i]) / dy).astype(int)
    ks = k0[:, None] + np.arange(-span, span + 1)[None, :]
    dx = xs[i] - xy[j, 0]
    dyk = y0[i][:, None] + ks * dy - xy[j, 1][:, None]
    r = np.minimum(np.sqrt(dx[:, None] ** 2 + dyk**2), support)  # W(2h) = 0
    w = K.w(r, h, xp=np) * dr * dr
    ok = (ks >= 0) & (ks < ny) & (w > 0)
    np.add.at(out, (np.broadcast_to(i[:, None], ks.shape)[ok], ks[ok]), w[ok])
    return out


def _surface(phi, y0, dy, floor):
    """The highest crossing of FRACTION in each row of `phi` (linear), or `floor` if none."""
    above = phi >= FRACTION
    any_ = above.any(axis=1)
    top = phi.shape[1] - 1 - np.argmax(above[:, ::-1], axis=1)
    nxt = np.minimum(top + 1, phi.shape[1] - 1)
    rows = np.arange(phi.shape[0])
    a, b = phi[rows, top], phi[rows, nxt]
    frac = np.where((nxt > top) & (a > b), (a - FRACTION) / np.where(a > b, a - b, 1.0), 0.0)
    y = y0 + (top + np.clip(frac, 0.0, 1.0)) * dy
    return np.where(any_, np.maximum(y, floor), floor)


def level(xy, x_stations, dr, floor, h):
    """Water-surface elevation at `x_stations` (m): see the module docstring. `xy`: ``[n, 2]``
    active fluid positions; `floor`: the bed elevation at each station (the level of a dry
    station)."""
    xs = np.asarray(x_stations, float)
    floor = np.broadcast_to(np.asarray(floor, float), xs.shape).copy()
    if xy.shape[0] == 0 or xs.size == 0:
        return floor
    dy = GRID * dr
    y_lo = min(float(floor.min()), float(xy[:, 1].min())) - K.SUPPORT * h
    y_hi = float(xy[:, 1].max()) + K.SUPPORT * h
    ny = int(math.ceil((y_hi - y_lo) / dy)) + 1
    phi = fraction_columns(xy, xs, np.full(xs.shape, y_lo), ny, dy, dr, h)
    return _surface(phi, y_lo, dy, floor)


def front(xy, dr, h):
    """The surge front (m): the largest x where φ reaches 0.5 somewhere on the vertical (the
    level stands above the bed), linear between columns dr/4 apart; nan without water."""
    if xy.shape[0] == 0:
        return math.nan
    dx = dy = GRID * dr
    x_hi = float(xy[:, 0].max()) + K.SUPPORT * h
    x_lo = float(xy[:, 0].min()) - K.SUPPORT * h
    y_lo = float(xy[:, 1].min()) - K.SUPPORT * h
    ny = int(math.ceil((float(xy[:, 1].max()) + K.SUPPORT * h - y_lo) / dy)) + 1
    width = 64 * dr
    while x_hi > x_lo:  # from the leading particle upstream, a window at a time
        xs = np.arange(x_hi, max(x_lo, x_hi - width) - dx, -dx)
        peak = fraction_columns(xy, xs, np.full(xs.shape, y_lo), ny, dy, dr, h).max(axis=1)
        wet = np.nonzero(peak >= FRACTION)[0]
        if wet.size:
            k = wet[0]
            if k == 0:
                return float(xs[0])
            a, b = peak[k], peak[k - 1]  # b < FRACTION <= a, one column downstream
            return float(xs[k] + dx * (a - FRACTION) / (a - b))
        x_hi = float(xs[-1])
    return math.nan


def probe_pressure(position, pressure, fluid, probes, h, xp=np):
    """Pressure at each point of `probes` (``[P, 2]``, m): the kernel-weighted (Shepard) mean
    of the pressures of the fluid particles within 2h, as SPH codes read a pressure sensor (on
    a wall the kernel covers the fluid side only). `fluid` is 1 for an active fluid particle
    and 0 for any other (``[N]``). Not the wall particles: their Neumann pressures spike at an
    impact (a prototype of Buchner's tank at dr = H/40, over the 63 points with P >= 0.1: 113 %
    mean error with them, 55 % without). Where no fluid particle is that near, the sensor is
    dry and reads the air's gauge pressure, 0.

    The runs read it on the host (``xp=numpy``); a calibration's rollout reads it traced and
    differentiated (``xp=jax.numpy``, `_rollout.Rollout` with pressure points): one reading."""
    probes = xp.reshape(xp.asarray(probes, dtype=position.dtype), (-1, 2))
    d = position[None, :, :] - probes[:, None, :]
    d2 = xp.sum(d * d, axis=-1)
    # a finite gradient where a particle sits on the probe (in float32 too)
    r = xp.sqrt(xp.maximum(d2, np.finfo(position.dtype).tiny))
    reach = K.SUPPORT * h
    w = xp.where(r < reach, K.w(xp.minimum(r, reach), h, xp=xp), 0.0) * fluid[None, :]
    total = xp.sum(w, axis=1)
    return xp.sum(w * pressure[None, :], axis=1) / xp.where(total > 0, total, 1.0)  # dry: 0
