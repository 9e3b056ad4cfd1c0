"""A gate lifted at t = 0 (`geometry.gate`, `SceneConfig.gate`): its particles, its motion,
the water it holds and releases, and its pairs with the other walls."""

import dataclasses
import pathlib
import warnings

import numpy as np
import pytest

import jisph
from jisph import _kernels as K
from jisph import Simulation
from jisph import _neighbors as nb
from jisph._cases import CaseError, load_case
from jisph._state import Kind

GATE = pathlib.Path(__file__).parent / "data" / "gate.toml"
X0, DR = 0.1, 0.01  # the gate's upstream face and the spacing of tests/data/gate.toml


@pytest.fixture(scope="module")
def scene():
    from jisph._scenes import GeometryWarning

    with pytest.warns(GeometryWarning, match="12 fluid particles .* where the gate stands"):
        return load_case(GATE).build()


def test_gate_has_a_wall_line_and_two_dummy_lines_on_each_face(scene):
    g = scene.geometry
    mv, kind, x, nrm = g.moving, g.kind, g.position, g.normal
    walls = mv & (kind == Kind.WALL)
    up = walls & (np.abs(x[:, 0] - (X0 + 0.5 * DR)) < 1e-9) & (x[:, 1] > 0.5 * DR)
    down = walls & (np.abs(x[:, 0] - (X0 + 5.5 * DR)) < 1e-9) & (x[:, 1] > 0.5 * DR)
    bottom = walls & (np.abs(x[:, 1]) < 1e-9)  # on the floor (the gate is sunk by dr/2)
    assert up.sum() >= 13 and down.sum() >= 13 and bottom.sum() == 6
    assert np.allclose(nrm[up], [1.0, 0.0]) and np.allclose(nrm[down], [-1.0, 0.0])
    assert np.allclose(nrm[bottom & (x[:, 0] > X0 + DR) & (x[:, 0] < X0 + 5 * DR)], [0.0, 1.0])
    # the faces at spacing dr, up to the top
    assert np.allclose(np.diff(np.sort(x[up, 1])), DR)
    # each dummy copies a wall particle of the gate, k dr behind it along the normal
    dummies = np.nonzero(mv & (kind == Kind.DUMMY))[0]
    # two complete dummy lines behind each face (the bottom corners are cut by the mitres)
    for col in (1.5, 2.5, 3.5, 4.5):
        line = mv & (kind == Kind.DUMMY) & (np.abs(x[:, 0] - (X0 + col * DR)) < 1e-9)
        assert line.sum() >= up.sum() - 1
    w = g.mirror[dummies]
    assert np.all(mv[w]) and np.all(kind[w] == Kind.WALL)
    lag = np.sum((x[dummies] - x[w]) * nrm[w], axis=1)
    assert np.all(np.isin(np.round(lag / DR, 6), [1.0, 2.0]))
    # the gate's particles fill its 6 dr at spacing dr: every pair at least ~dr apart
    gp = x[mv]
    d = np.linalg.norm(gp[:, None] - gp[None], axis=-1) + 10 * np.eye(len(gp))
    assert d.min() > 0.7 * DR
    # the bed's dummies copy the bed's walls, never the gate's
    assert not np.any(mv[g.mirror[~mv & (kind == Kind.DUMMY)]])


def test_water_is_filled_clear_of_the_gate_and_the_rest_counted(scene):
    g = scene.geometry
    fluid = g.position[g.kind == Kind.FLUID]
    inside = (fluid[:, 0] > X0 - 0.5 * DR + 1e-9) & (fluid[:, 0] < X0 + 6.5 * DR - 1e-9)
    assert not np.any(inside)
    # reservoir 10 x 10, tailwater 40 x 2 less the 6 x 2 under the gate
    assert scene.info["gate"]["fluid_not_filled"] == 12
    assert len(fluid) == 100 + 80 - 12
    assert scene.info["gate"]["thickness"] == pytest.approx(6 * DR)


def test_gate_is_lifted_at_its_speed_then_stops_and_releases_the_water(scene):
    sim = Simulation.from_scene(scene, chunk_steps=32)
    g = scene.geometry
    mv = g.moving
    fluid = g.kind == Kind.FLUID
    upstream = fluid & (g.position[:, 0] < X0)
    for t, lift, speed in ((0.05, 0.05, 1.0), (0.25, 0.15, 0.0)):
        state = sim.advance(t)
        x, u = np.asarray(state.position), np.asarray(state.velocity)
        assert np.allclose(x[mv, 0], g.position[mv, 0], atol=0, rtol=0)
        assert np.allclose(x[mv, 1] - g.position[mv, 1], lift, atol=1e-12)
        assert np.allclose(u[mv], [0.0, speed])
        assert np.all(u[~mv & ~fluid] == 0.0)  # the bed never moves
        # no water gets into the gate, where it is now: none past its wall lines (the fluid
        # pressed against a face comes within 0.33 dr of its wall line, measured; the fixed
        # bed of this run within 0.39 dr)
        yb = lift
        inside = (fluid & (x[:, 0] > X0 + 0.5 * DR) & (x[:, 0] < X0 + 5.5 * DR)
                  & (x[:, 1] > yb) & (x[:, 1] < yb + 0.15))  # the wall lines' box
        assert not np.any(inside), x[inside]
        near = np.min(np.linalg.norm(x[fluid][:, None] - x[mv & (g.kind == Kind.WALL)][None],
                                     axis=-1))
        assert near > 0.25 * DR
    assert np.all(np.isfinite(x))
    # the reservoir runs out under the gate: a third of it is past the gate by 0.25 s (0.33
    # measured; none with the gate closed, below)
    assert np.mean(x[upstream, 0] > X0 + 6 * DR) > 0.25


def test_a_closed_gate_holds_the_water():
    """A gate that stays on the floor (lifted by 1e-9 m) is a wall between two bodies of
    water: the reservoir stays behind it, although the gate and the bed share no pairs (a
    control on the test above, where the same water runs out)."""
    case = load_case(GATE, **{"geometry.gate": {"x": X0, "height": 0.15, "speed": 1e-6,
                                                 "lift": 1e-9}, "run.t_end": 0.25})
    scene = case.build()
    g = scene.geometry
    upstream = (g.kind == Kind.FLUID) & (g.position[:, 0] < X0)
    state = Simulation.from_scene(scene, chunk_steps=32).advance(0.25)
    x = np.asarray(state.position)
    # none past the upstream face's wall line (pressed against the face, some come within
    # 0.3 dr of it, as against the fixed walls)
    assert np.all(x[upstream, 0] < X0 + 0.5 * DR), x[upstream & (x[:, 0] >= X0 + 0.5 * DR)]
    assert np.all(np.isfinite(x))


def test_a_fast_gate_sets_the_time_step():
    """The gate's speed enters the CFL step (10) like a particle's, from the first step: a gate
    at 20 m/s (20 times the water's u_ref) moves cfl dr per step, within what the neighbour
    list covers, and the run goes on (without it the first step would move it 2 dr)."""
    case = load_case(GATE, **{"geometry.gate": {"x": X0, "height": 0.15, "speed": 20.0,
                                                 "lift": 0.15}})
    scene = case.build()
    sim = Simulation.from_scene(scene, chunk_steps=32)
    sim.advance(0.01)
    h = sim.history
    t, dt = np.asarray(h["time"]), np.asarray(h["dt"])
    moving = t - dt < 0.15 / 20.0 - 1e-12
    cfl = float(scene.params.cfl)
    assert moving.sum() > 50
    assert dt[moving].max() <= cfl * DR / 20.0 * (1 + 1e-9)
    lifted = np.asarray(sim.state.position)[scene.geometry.moving, 1] - scene.geometry.position[
        scene.geometry.moving, 1]
    assert np.allclose(lifted, 0.15, atol=1e-12)


def test_gate_shares_no_static_pairs_with_the_bed(scene):
    state, cfg = scene.state, scene.config
    h = float(scene.params.h_over_dr) * DR
    mv = cfg.moving_mask(state.n)
    pairs = nb.solid_pairs(scene.spec, state, K.SUPPORT * h, DR, moving=mv)
    assert not np.any(mv[pairs.i] != mv[pairs.j])
    assert np.any(mv[pairs.i] & mv[pairs.j])  # the gate's own pairs are kept
    # control: at t = 0 the gate stands on the bed, so without the mask there are such pairs
    every = nb.solid_pairs(scene.spec, state, K.SUPPORT * h, DR)
    assert np.any(mv[every.i] != mv[every.j])


def test_gate_gives_the_same_trajectory_with_and_without_static_solid_pairs(scene):
    off = dataclasses.replace(scene, config=dataclasses.replace(scene.config,
                                                                static_solid_pairs=False))
    out = []
    for sc in (scene, off):
        sim = Simulation.from_scene(sc, chunk_steps=32)
        state = sim.advance(0.06)
        out.append((sim.steps, np.asarray(state.position), np.asarray(state.pressure)))
    (n0, x0, p0), (n1, x1, p1) = out
    assert n0 == n1 > 20
    assert np.abs(x1 - x0).max() < 1e-12
    assert np.abs(p1 - p0).max() < 1e-8 * np.abs(p0).max()


@pytest.mark.parametrize("gate, match", [
    ({"x": X0, "height": 0.15, "speed": 1.0}, "missing key"),
    ({"x": X0, "height": 0.15, "speed": 1.0, "lift": 0.1, "width": 0.1}, "unknown key 'width'"),
    ({"x": X0, "height": 0.05, "speed": 1.0, "lift": 0.1}, "gate.height = 0.05"),
    ({"x": X0, "height": 0.15, "speed": 0.0, "lift": 0.1}, r"gate.speed = 0.0; allowed: > 0"),
    ({"x": X0, "height": 0.15, "speed": 1.0, "lift": -0.1}, "gate.lift = -0.1"),
    ({"x": 0.7, "height": 0.15, "speed": 1.0, "lift": 0.1}, "gate.x = 0.7"),
    ({"x": 0.47, "height": 0.15, "speed": 1.0, "lift": 0.1}, "must end before"),
])
def test_bad_gates_name_the_key(gate, match):
    with pytest.raises(CaseError, match=match):
        load_case(GATE, **{"geometry.gate": gate}).build()


def test_gate_on_a_bed_feature_or_off_the_wall_lattice_is_refused():
    hump = {"geometry.bed": [{"shape": "triangle", "toe": 0.05, "base": 0.2, "height": 0.01}]}
    with pytest.raises(CaseError, match="flat floor"):
        load_case(GATE, **hump).build()
    with pytest.raises(CaseError, match="not on the lattice.*nearest: 0.1"):
        load_case(GATE, **{"geometry.walls": "lattice",
                           "geometry.gate": {"x": 0.1031, "height": 0.15, "speed": 1.0,
                                             "lift": 0.1}}).build()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = load_case(GATE, **{"geometry.walls": "lattice"}).build()
    assert scene.config.gate is not None


def test_gate_speed_is_a_parameter_not_scene_data(scene):
    """The lifting speed is `Params.gate_speed` (taken from geometry.gate.speed): the same scene
    run with another value lifts its gate at that speed and stops it at lift / speed, and the
    time step of its first step counts it (decisions.md D10)."""
    assert float(scene.params.gate_speed) == 1.0  # tests/data/gate.toml's speed
    assert scene.config.gate[1] == 0.15  # the lift stays scene data
    mv = scene.geometry.moving
    slow = dataclasses.replace(scene, params=scene.params.replace(
        gate_speed=scene.params.gate_speed * 0.5))
    sim = Simulation.from_scene(slow, chunk_steps=32)
    for t, lift, speed in ((0.05, 0.025, 0.5), (0.35, 0.15, 0.0)):  # stops at 0.3 s
        state = sim.advance(t)
        x, u = np.asarray(state.position), np.asarray(state.velocity)
        assert np.allclose(x[mv, 1] - scene.geometry.position[mv, 1], lift, atol=1e-12)
        assert np.allclose(u[mv], [0.0, speed])
    with pytest.raises(ValueError, match="gate_speed must be > 0"):
        jisph.Params.create(gate_speed=0.0)
    with pytest.raises(ValueError, match=r"gate = \(rows, lift\)"):
        dataclasses.replace(scene.config, gate=(scene.config.gate[0], 1.0, 0.15))
