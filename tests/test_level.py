"""The one reading of level and front (`_reading`, decisions.md D7): a flat surface to 0.01 dr,
a sloped one, a dry bed and a dry hump (level = bed there), spray ignored, and
`Result.level(x, t)` interpolation."""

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
    assert np.all(np.abs(lv - 0.5) <= 0.01 * tank.config.dr)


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
               stations=np.zeros(0), station_levels=np.zeros((2, 0)), front=np.zeros(2),
               outflow=np.zeros(2),
               lost=np.zeros(2), snapshots={}, error=None, wall_time=0.0)
    xs, ts = np.array([0.25, 1.5, 2.0]), np.array([0.5, 0.1, 1.0])
    assert np.allclose(r.level(xs, ts), xs + ts)
    with pytest.raises(ValueError, match="t outside"):
        r.level(0.5, 1.5)
    with pytest.raises(ValueError, match="x outside"):
        r.level(-1.0, 0.5)


def test_bore_analysis_splits_a_wet_bed_error_at_the_bore():
    """A computed bore 0.1 m ahead of a measured one on still water digitised 2 mm too high:
    the fronts, the lead, the data's own error ahead of the bore and the floors of its
    registration come out exactly."""
    import types

    from jisph._validate import bore_analysis, relative_error

    d, dr = 0.038, 0.004
    step = lambda x, xf: np.where(x < xf, 0.09, d)  # noqa: E731 (a bore at xf)
    class Case(dict):  # what bore_analysis reads of a Case: its geometry and dr
        pass

    case = Case(geometry={"x_start": 0.0, "x_end": 1.5})
    case.dr = dr
    result = types.SimpleNamespace(case=case, level=lambda x, t: step(np.asarray(x), 0.5 + t))
    t = np.repeat([0.1, 0.2], 50)
    x = np.tile(np.linspace(0.2, 1.4, 50), 2)
    meas = np.where(x < 0.4 + t, 0.09, d + 0.002)  # measured bore 0.1 m behind, still + 2 mm
    comp = result.level(x, t)
    cmp = dict(t=t, x=x, measured=meas, error=relative_error(comp, meas))
    b = bore_analysis(result, cmp, d)
    for row, tt in zip(b["rows"], (0.1, 0.2)):
        # fronts: the last measured point before the step, the last grid point before it
        assert row["front_measured"] == pytest.approx(x[(x < 0.4 + tt)].max())
        assert row["front_computed"] == pytest.approx(0.5 + tt, abs=dr / 4 + 1e-12)
        assert row["lead"] == pytest.approx(row["front_computed"] - row["front_measured"])
        assert 0.1 - dr / 4 - 1e-12 <= row["lead"] < 0.1 + (x[1] - x[0])
    ahead = x > np.array([r["front_measured"] for r in b["rows"]]).repeat(50) + 2 * d
    assert b["n_ahead"] == ahead.sum() > 0
    assert b["floor_ahead"] == pytest.approx(0.002 / 0.04)  # the still level vs the data
    # ahead, the computed level is the still level except between the two fronts
    assert b["error_ahead"] == pytest.approx(cmp["error"][ahead].mean())
    assert b["floor_all"] == pytest.approx(0.05 * ahead.sum() / len(t))
    # digitisation: the still water ahead reads 2 mm high; the same 2 mm behind the front
    # are 0.002/meas (0.002/0.09 in the bore), the same relative error 0.002/0.04
    for row in b["rows"]:
        assert row["abs_ahead"] == pytest.approx(0.002)
    assert b["floor_abs_all"] == pytest.approx(
        (0.05 * ahead.sum() + np.sum(0.002 / meas[~ahead])) / len(t))
    assert b["floor_rel_all"] == pytest.approx(0.05)


def test_front_reads_the_edge_of_the_water_and_ignores_lone_droplets():
    """`_reading.front`: on a lattice block the edge of its cells (x1) to 0.01 dr at two
    resolutions; a lone droplet ahead and a pair of touching ones (kernel sums 0.32 and 0.49,
    below 0.5) do not move it; no water: nan (decisions.md D7)."""
    from jisph import _reading

    for dr in (0.01, 0.005):
        h = 1.2 * dr
        block = geo.lattice_block(0.0, 1.0, 0.0, 0.2, dr)
        assert _reading.front(block, dr, h) == pytest.approx(1.0, abs=0.01 * dr)
        lone = np.vstack([block, [[1.5, 0.05]], [[2.0, 0.05], [2.0 + dr, 0.05]]])
        assert _reading.front(lone, dr, h) == pytest.approx(1.0, abs=0.01 * dr)
    assert np.isnan(_reading.front(np.zeros((0, 2)), 0.01, 0.012))


def test_level_reads_the_surface_of_a_lattice_and_ignores_spray():
    """On a lattice block the level is its top (top row + dr/2) to 0.01 dr; lone droplets and
    a touching pair above it are not water; a dry station reads the bed."""
    from jisph import _reading

    dr, h = 0.01, 0.012
    block = geo.lattice_block(0.0, 1.0, 0.0, 0.2, dr)
    x = np.array([0.2, 0.5, 0.8])
    np.testing.assert_allclose(_reading.level(block, x, dr, 0.0, h), 0.2, atol=0.01 * dr)
    spray = np.vstack([block, [[0.5, 0.3]], [[0.2, 0.35], [0.2 + dr, 0.35]]])
    np.testing.assert_allclose(_reading.level(spray, x, dr, 0.0, h), 0.2, atol=0.01 * dr)
    assert _reading.level(block, [1.5], dr, 0.07, h)[0] == 0.07
