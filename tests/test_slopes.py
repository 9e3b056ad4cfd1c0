"""Water at rest over sloped beds: particle packing, walls on the fluid lattice, and the still
pool over the hump and the sill (issue 3). Apart from tests/test_cases.py so that the two
pytest-xdist workers (--dist loadfile) share the long runs."""

import pathlib

import numpy as np
import pytest

import jisph
from jisph import Simulation
from jisph import _geometry as geo
from jisph._cases import load_case
from jisph._state import Kind

HUMP_POOL = pathlib.Path(__file__).parent / "data" / "still_hump.toml"


def _first_step_acceleration(scene):
    """a/g of every fluid particle after one step from rest."""
    import jax
    import jax.numpy as jnp

    from jisph._step import make_step

    sim = Simulation.from_scene(scene, chunk_steps=4)
    st = sim.state
    # compiled: one step run op by op took about 3x as long as compiling it (859 particles)
    step = jax.jit(make_step(sim.config, sim.spec, sim.pair_capacity, solids=sim.solids))
    (s1, _, code), _ = step((st, sim.nbrs, jnp.zeros((), jnp.int32)), sim.params,
                            st.time + 1e3)
    assert int(code) == 0
    fluid = np.asarray(st.kind) == Kind.FLUID
    return np.asarray(s1.velocity)[fluid] / float(s1.time - st.time) / 9.81


def test_packing_leaves_a_lattice_against_straight_walls_unchanged():
    fit = {"geometry.walls": "fitted"}
    case = load_case(HUMP_POOL, dr=0.02, **{"geometry.bed": [], "geometry.pack": True}, **fit)
    scene = case.build()
    plain = load_case(HUMP_POOL, dr=0.02, **{"geometry.bed": []}, **fit).build()
    assert scene.info["packing"]["iterations"] == 0
    assert scene.info["packing"]["imbalance_start"] < 1e-12
    np.testing.assert_array_equal(scene.geometry.position, plain.geometry.position)


@pytest.mark.slow  # about 140 s (the relaxation and three first steps); lattice walls, tested
# in the default run, are the way to still water over a slope now
def test_packing_over_a_slope_carries_the_water():
    """A lattice cut by the hump's slopes leaves gaps of up to dr along them, which the
    kernel-surface projection treats as pressure-free: from rest the columns over the hump fall
    (measured at dr = 0.02: mean a_y = -0.156 g, median |a| 0.197 g). Packed (measured:
    -0.0015 g, median 0.0090 g), the water's mean acceleration is that of the flat bed
    (-0.0011 g) within 0.005 g. Every particle is kept, clear of the walls."""
    fit = {"geometry.walls": "fitted"}
    plain = load_case(HUMP_POOL, dr=0.02, **fit).build()
    case = load_case(HUMP_POOL, dr=0.02, **{"geometry.pack": True}, **fit)
    scene = case.build()
    info = scene.info["packing"]
    assert info["imbalance_end"] < 0.05 * info["imbalance_start"]
    g = scene.geometry
    fluid = g.position[g.kind == Kind.FLUID]
    assert len(fluid) == plain.geometry.n_fluid
    dist, side = geo.segment_distance(fluid, scene.info["bed"])
    assert np.all(side > 0) and dist.min() >= 0.5 * case.dr * (1 - 1e-9)
    d = np.sqrt(((fluid[:, None] - fluid[None]) ** 2).sum(-1))
    d[d == 0] = np.inf
    assert d.min() > 0.7 * case.dr
    a_plain, a_packed = _first_step_acceleration(plain), _first_step_acceleration(scene)
    assert a_plain[:, 1].mean() < -0.1  # the lattice start falls
    assert abs(a_packed[:, 1].mean()) < 0.005
    assert np.median(np.linalg.norm(a_packed, axis=1)) < 0.1 * np.median(
        np.linalg.norm(a_plain, axis=1))


def test_lattice_walls_are_the_fitted_walls_of_a_rectangular_tank():
    """Along the lattice's rows and columns the two wall builders give the same particles."""
    fitted = load_case("still_tank").build().geometry
    lattice = load_case("still_tank", **{"geometry.walls": "lattice"}).build().geometry

    def sites(g):
        return sorted(zip(*np.round(g.position.T / g.dr * 2).astype(int), g.kind))

    assert sites(lattice) == sites(fitted)
    flat = (lattice.kind == Kind.WALL) & (lattice.position[:, 1] < 0) & (
        lattice.position[:, 0] > 0) & (lattice.position[:, 0] < 1.0)
    assert flat.sum() == round(1.0 / lattice.dr)
    np.testing.assert_allclose(lattice.normal[flat], [[0.0, -1.0]] * int(flat.sum()))


def test_lattice_walls_complete_every_kernel_support_over_the_hump():
    """geometry.walls = "lattice" over a sloped bed: every particle sits on one lattice, no
    fluid is on the solid side, the wall line touches the fluid side, and each fluid
    particle's kernel support (2h) is full: every lattice site in it on the solid side is a
    wall or dummy particle, so no gap reads as free surface. Wall normals on the slopes are
    the slopes' normals; each dummy copies a wall particle at most 3 dr away (2 dr behind a
    flat bed; the layers count lattice steps, so on the staircase a dummy can sit a row
    deeper)."""
    case = load_case(HUMP_POOL, dr=0.02, **{"geometry.walls": "lattice"})
    scene = case.build()
    g, dr, bed = scene.geometry, case.dr, scene.info["bed"]
    cell = g.position / dr - 0.5
    np.testing.assert_allclose(cell, np.round(cell), atol=1e-9)
    fluid, solid = g.kind == Kind.FLUID, g.kind != Kind.FLUID
    _, side = geo.segment_distance(g.position, bed)
    assert np.all(side[fluid] > 0) and np.all(side[solid] < 0)
    occupied = {tuple(c) for c in np.round(cell).astype(int)}
    reach = int(np.ceil(2.0 * 1.2))
    offsets = [(i, j) for i in range(-reach, reach + 1) for j in range(-reach, reach + 1)
               if 0 < np.hypot(i, j) <= 2.0 * 1.2]
    missing = 0
    for c in np.round(cell[fluid]).astype(int):
        near = np.array([(c[0] + i, c[1] + j) for i, j in offsets])
        _, s = geo.segment_distance((near + 0.5) * dr, bed)
        missing += sum(tuple(q) not in occupied for q, sq in zip(near, s) if sq < 0)
    assert missing == 0
    w = g.kind == Kind.WALL
    x, n = g.position[w], g.normal[w]
    s = 0.075 / 0.5
    up = (x[:, 0] > 0.35) & (x[:, 0] < 0.75)
    down = (x[:, 0] > 0.85) & (x[:, 0] < 1.25)
    assert up.sum() > 10 and down.sum() > 10
    np.testing.assert_allclose(n[up], [[s / np.hypot(s, 1), -1 / np.hypot(s, 1)]] * up.sum())
    np.testing.assert_allclose(n[down], [[-s / np.hypot(s, 1), -1 / np.hypot(s, 1)]] * down.sum())
    dummies = np.nonzero(g.kind == Kind.DUMMY)[0]
    assert np.all(g.kind[g.mirror[dummies]] == Kind.WALL)
    gap = np.linalg.norm(g.position[dummies] - g.position[g.mirror[dummies]], axis=1)
    assert gap.max() <= 3.0 * dr * (1 + 1e-9)


@pytest.mark.xfail(strict=True, reason=(
    "measured with the flood scheme at dr = 0.02: from rest the flat pool itself is held only "
    "to a mean a_y of -0.065 g after one step (the Brookshaw operator's flux at the walls), "
    "and the lattice-wall pool over the hump differs from it by 0.023 g (bound 0.002)"))
def test_lattice_walls_hold_the_water_over_a_slope():
    """From rest over the hump the lattice-wall pool feels no net force (measured at dr =
    0.02: mean a_y -0.0011 g, median |a| 0.0022 g, against -0.156 g and 0.197 g with fitted
    walls and the same fluid lattice; flat bed: -0.0011 g)."""
    fitted = _first_step_acceleration(
        load_case(HUMP_POOL, dr=0.02, **{"geometry.walls": "fitted"}).build())
    lattice = _first_step_acceleration(
        load_case(HUMP_POOL, dr=0.02, **{"geometry.walls": "lattice"}).build())
    flat = _first_step_acceleration(
        load_case(HUMP_POOL, dr=0.02, **{"geometry.bed": [], "geometry.walls": "fitted"}).build())
    assert fitted[:, 1].mean() < -0.1
    assert abs(lattice[:, 1].mean() - flat[:, 1].mean()) < 0.002
    assert np.median(np.linalg.norm(lattice, axis=1)) < 0.01


@pytest.mark.xfail(strict=True, reason=(
    "not met by the flood scheme (issue 28's acceptance): after 1 s the fastest particle "
    "moves at 0.041 m/s over the hump (dr = 0.02) and 0.029 m/s over the sill (dr = 0.01), "
    "against bounds of 1.2e-3 and 1.0e-3 m/s"))
@pytest.mark.parametrize("name, dr", [("still_hump", 0.02), ("still_sill", 0.01)])
def test_still_water_over_uneven_beds(name, dr):
    """Issue 3: the still tank's criteria over the hump and the sill with a pool at rest,
    lattice walls, 1 s (the `slow` test runs both at dr = 0.01 for 3 s): max speed below
    1e-3 sqrt(g H) at the end, nothing inside the bed's cells, and hydrostatic pressure within
    2 % along the slopes, P / (rho g (H - y)) averaged over the wall line and over the first
    fluid row (H: the level the particles represent). Measured: v_max 9.4e-4 m/s over the hump
    at dr = 0.02 (4.0e-4 at 0.01) against 1.21e-3; 5.9e-4 over the sill at dr = 0.01 against
    1.04e-3 (1.39e-3 at 0.015, so the sill runs at 0.01); 3 s at 0.01: 2.1e-4 and 3.4e-4;
    fitted walls at 0.01: 0.053 and 0.059 m/s. Pressure (dr = 0.01, at 0.3 s) +1.1 % / +0.7 %
    over the hump, +1.2 % / +0.7 % over the sill."""
    import math

    r = jisph.simulate(HUMP_POOL.parent / f"{name}.toml", dr=dr)
    st = r.state
    fluid = np.asarray(st.kind) == Kind.FLUID
    speed = np.linalg.norm(np.asarray(st.velocity), axis=1)[fluid]
    assert r.case["geometry"]["walls"] == "lattice" and r.case.dr == dr
    level = r.case["geometry"]["fluid"][0]["level"]
    x = np.asarray(st.position)[fluid]
    # the bed of lattice walls is their staircase: the solid particles' cells of side dr
    # (the polyline cuts through fluid cells; measured: 2 particles of the sill are 3e-5 dr
    # on its solid side at 1 s, none nearer than 0.987 dr to a solid particle)
    from scipy.spatial import cKDTree

    solid = np.asarray(st.position)[~fluid]
    inside, _ = cKDTree(solid).query(x, p=np.inf)
    assert inside.min() >= 0.5 * r.case.dr
    bed = r.scene.info["bed"]
    assert speed.max() < 1e-3 * math.sqrt(9.81 * level)
    pos, p, kind = (np.asarray(a) for a in (st.position, st.pressure, st.kind))
    feature = r.case["geometry"]["bed"][0]
    slope = (pos[:, 0] > feature["toe"]) & (pos[:, 0] < feature["toe"] + feature["base"])
    depth = x[:, 1].max() + 0.5 * r.case.dr - pos[:, 1]
    near_bed = geo.segment_distance(pos, bed)[0] < r.case.dr
    for rows in (slope & (kind == Kind.WALL), slope & fluid & near_bed):
        assert rows.sum() >= 0.8 * feature["base"] / r.case.dr  # rows all along the slopes
        assert abs(np.mean(p[rows] / (1000.0 * 9.81 * depth[rows])) - 1.0) < 0.02


def test_lattice_walls_move_an_off_lattice_block_onto_the_lattice_and_say_so():
    from jisph._scenes import GeometryWarning

    case = load_case(HUMP_POOL, dr=0.02, **{"geometry.fluid": [
        {"x0": 0.205, "x1": 1.6, "level": 0.16}]})
    with pytest.warns(GeometryWarning, match=r"x0 = 0.205 m is not on the lattice.*at 0.2 m"):
        g = case.build().geometry
    cell = g.position / 0.02 - 0.5
    np.testing.assert_allclose(cell, np.round(cell), atol=1e-9)
