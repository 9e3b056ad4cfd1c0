"""Pressure sensors as calibration data (issue 31: Buchner's wall pressure): the one sensor
reading (`_reading.probe_pressure`) on the host and traced, the piezometric level a rollout
returns for a sensor, its eq. (22) against the validator's, and its gradient through the CG
adjoint against central differences."""


import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import _calibrate as C
from jisph import _reading
from jisph._validate import pressure_points, relative_error


def test_sensor_reading_is_one_function_on_the_host_and_traced():
    """Shepard mean of the fluid within 2h: numpy and jax.numpy agree, a linear pressure field
    on a square lattice is read exactly at an interior point (the support is symmetric), the
    wall particles (fluid = 0) are not read, and a dry sensor reads 0."""
    dr, h = 0.01, 0.012
    g = np.arange(-10, 11) * dr
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    p = 1000.0 + 3e4 * xy[:, 0] - 9810.0 * xy[:, 1]
    fluid = np.ones(len(xy))
    probes = np.array([[0.0, 0.0], [0.5 * dr, 0.5 * dr], [1.0, 1.0]])
    host = _reading.probe_pressure(xy, p, fluid, probes, h)
    traced = np.asarray(_reading.probe_pressure(jnp.asarray(xy), jnp.asarray(p),
                                                jnp.asarray(fluid), probes, h, xp=jnp))
    np.testing.assert_allclose(traced, host, rtol=1e-12)
    exact = 1000.0 + 3e4 * probes[:2, 0] - 9810.0 * probes[:2, 1]
    np.testing.assert_allclose(host[:2], exact, rtol=1e-12)
    assert host[2] == 0.0  # dry
    # a "wall" half (fluid = 0) with a pressure spike is not read
    wall = xy[:, 1] < 0
    spiked = np.where(wall, 1e9, p)
    fl = (~wall).astype(float)
    only = _reading.probe_pressure(xy[~wall], p[~wall], np.ones(int(fl.sum())), probes[:1], h)
    np.testing.assert_allclose(_reading.probe_pressure(xy, spiked, fl, probes[:1], h), only,
                               rtol=1e-12)


def test_pressure_data_become_piezometric_levels_with_the_validators_error():
    """Buchner's series as calibration points: the selection of the validator (t <= t_end,
    P >= p_min), at the case's probe, as y + P·H; eq. (22) of such levels is the validator's
    relative pressure error."""
    case = jisph.load_case("buchner_2002")
    entry = next(e for e in case["outputs"]["data"] if e["kind"] == "pressure")
    pts = C.case_data_points(case)
    t, p_meas = pressure_points(case, entry, case.t_end)
    x_p, y_p = case["outputs"]["probes"][entry["probe"]]
    sensor = np.isfinite(pts["y"])
    assert sensor.sum() == len(t) > 20 and sensor.all()  # Buchner lists pressures only
    np.testing.assert_array_equal(pts["t"], t)
    assert np.all(pts["x"] == x_p) and np.all(pts["y"] == y_p) and np.all(pts["bed"] == y_p)
    np.testing.assert_allclose(pts["level"], y_p + p_meas * entry["H"], rtol=1e-14)
    p_comp = p_meas * (1.0 + 0.3 * np.sin(np.arange(len(t))))  # any computed series
    got = C.misfit_summary(y_p + p_comp * entry["H"], pts["level"], pts["bed"])
    assert got["eq22_mean"] == pytest.approx(float(relative_error(p_comp, p_meas).mean()),
                                             rel=1e-12)
    # level data carry no height
    assert np.all(np.isnan(C.case_data_points(jisph.load_case("spheric_test5"))["y"]))


A, DR = 0.05, 0.05 / 6
T_OBS = np.array([0.12, 0.15, 0.18, 0.21])  # the surge reaches the right wall at 0.13-0.15 s
KW = {"dt_max": 5e-4, "cg_rtol": 1e-10}


@pytest.fixture(scope="module")
def collapse():
    """The notebook's small column collapse (a = 0.05 m, a/dr = 6, tank 4a) with a sensor on
    the right wall at dr/2 above the bed and a level gauge at mid-tank."""
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A)
    wall_x = float(max(np.asarray(p)[:, 0].max() for p in scene.geometry.polylines))
    n = len(T_OBS)
    t = np.concatenate([T_OBS, T_OBS])
    x = np.concatenate([np.full(n, wall_x), np.full(n, 2 * A)])
    y = np.concatenate([np.full(n, 0.5 * DR), np.full(n, np.nan)])
    return scene, t, x, y, C.Rollout(scene, t, x, y_obs=y, params=scene.params, **KW)


def test_rollout_reads_a_sensor_as_its_piezometric_level(collapse):
    """A sensor point returns y + p/(ρ0 g) at the sensor, from the run's own pressures: the
    rollout with the sensor and the plain level rollout agree on the level points, and before
    the surge arrives the dry sensor reads its own height."""
    scene, t, x, y, with_sensor = collapse
    assert with_sensor.probes.shape == (1, 2) and list(np.unique(with_sensor.probe_of)) == [-1, 0]
    lv, info = with_sensor.run(scene.params)
    levels_only = C.Rollout(scene, t[np.isnan(y)], x[np.isnan(y)], params=scene.params, **KW)
    ref, _ = levels_only.run(scene.params)
    sensor = np.isfinite(y)
    # the same steps (the sensors' schedule is the levels' one): identical levels
    assert with_sensor.n_steps == levels_only.n_steps
    np.testing.assert_allclose(lv[~sensor], ref, rtol=1e-12)
    head = lv[sensor] - 0.5 * DR
    print({"t": T_OBS.tolist(), "pressure head at the wall (m)": head.tolist()})
    assert np.all(np.isfinite(head))
    # dry before the surge, then a positive head below the dam break's stagnation head:
    # the column's depth 2a plus u²/2g at Ritter's front speed u = 2 sqrt(g 2a), 4a
    assert head[0] == 0.0 and np.all(head[1:] > 0.0) and np.max(head) < 2 * A + 4 * A
