"""Water level from particles: a flat surface within dr/2, a sloped one, a dry bed and a dry
hump (level = bed there), and `Result.level(x, t)` interpolation."""

import numpy as np
import pytest

from jisph import _geometry as geo
from jisph._run import measure_level
from jisph._scenes import bed_elevation


def _level(state, x, dr, bed=None):
    return measure_level(state.position, state.kind, state.active, x, dr, bed)


def test_flat_surface(tank):
    x = np.linspace(0.05, 0.95, 19)
    lv = _level(tank.state, x, tank.config.dr)
    assert np.all(np.abs(lv - 0.5) <= tank.config.dr / 2)


def test_sloped_surface_and_dry_bed():
    dr = 0.01
    pts = geo.lattice_block(0.0, 1.0, 0.0, 0.3, dr)
    surface = 0.1 + 0.15 * pts[:, 0]  # a free surface sloping from 0.10 to 0.25 m
    pts = pts[pts[:, 1] < surface]
    kind, active = np.zeros(len(pts), int), np.ones(len(pts), bool)
    x = np.linspace(0.05, 0.95, 10)
    lv = measure_level(pts, kind, active, x, dr)
    assert np.all(np.abs(lv - (0.1 + 0.15 * x)) <= dr)  # dr/2 of the lattice + the slope over ±dr
    assert measure_level(pts, kind, active, [1.5], dr)[0] == 0.0  # dry: level = floor


def test_dry_hump_level_is_the_bed():
    bed = np.array([[0, 1], [0, 0], [1, 0], [1.5, 0.2], [2, 0], [3, 0], [3, 1.0]], float)
    x = np.array([0.5, 1.25, 1.5, 1.75, 2.5])
    assert np.allclose(bed_elevation(bed, x), [0, 0.1, 0.2, 0.1, 0])
    pts = np.zeros((0, 2))
    lv = measure_level(pts, np.zeros(0, int), np.zeros(0, bool), x, 0.01, bed)
    assert np.allclose(lv, [0, 0.1, 0.2, 0.1, 0])


def test_result_level_interpolates_and_refuses_outside():
    from jisph._run import Result

    t = np.array([0.0, 1.0])
    x = np.array([0.0, 1.0, 2.0])
    levels = np.array([[0.0, 1.0, 2.0], [1.0, 2.0, 3.0]])  # level = x + t
    r = Result(case=None, scene=None, simulation=None, t=t, x=x, levels=levels,
               stations=np.zeros(0), station_levels=np.zeros((2, 0)), front=np.zeros(2), outflow=np.zeros(2),
               lost=np.zeros(2), snapshots={}, error=None, wall_time=0.0)
    xs, ts = np.array([0.25, 1.5, 2.0]), np.array([0.5, 0.1, 1.0])
    assert np.allclose(r.level(xs, ts), xs + ts)
    with pytest.raises(ValueError, match="t outside"):
        r.level(0.5, 1.5)
    with pytest.raises(ValueError, match="x outside"):
        r.level(-1.0, 0.5)
