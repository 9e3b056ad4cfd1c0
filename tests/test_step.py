"""The step and the time loop: still water, mass, no retrace on new Params, dtypes, failures."""

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import Simulation
from conftest import fluid_mask, sqrt_gh

RHO, G = 1000.0, 9.81


def bed_pressure_error(scene, state):
    """Relative error of the pressure at the bed surface y = 0 against ρ g H.

    The bed surface lies midway between the wall line (y = −dr/2) and the first fluid row
    (y ≈ +dr/2), so its pressure is the mean of the two rows' mean pressures (middle 60 %).
    """
    x, p, k = (np.asarray(a) for a in (state.position, state.pressure, state.kind))
    dr, depth = scene.config.dr, 0.5
    mid = (x[:, 0] > 0.2) & (x[:, 0] < 0.8)
    wall = mid & (k == int(jisph.Kind.WALL)) & (np.abs(x[:, 1] + dr / 2) < 1e-9)
    row1 = mid & (k == int(jisph.Kind.FLUID)) & (x[:, 1] < dr)
    p_bed = 0.5 * (p[wall].mean() + p[row1].mean())
    return abs(p_bed / (RHO * G * depth) - 1.0)


def check_containment(state, length, dr):
    x = np.asarray(state.position)[fluid_mask(state)]
    assert x[:, 1].min() > 0.0, "a fluid particle is inside or below the bed"
    assert x[:, 0].min() > 0.0 and x[:, 0].max() < length, "a fluid particle crossed a wall"


@pytest.fixture(scope="module")
def tank_run(tank):
    """The acceptance run of issue 28: 1 m x 0.5 m of still water at dr = 0.02 m for 3 s with
    the default scheme ("flood", as every case)."""
    sim = Simulation.from_scene(tank, chunk_steps=256)
    state = sim.advance(3.0)
    return tank, sim, state


def test_still_tank_three_seconds(tank_run):
    """3 s of still water with the default scheme: hydrostatic bed pressure within 2 %, nothing
    in or beyond a wall, every solve converged, no step rejected. Measured: bed -1.3 %."""
    scene, sim, state = tank_run
    assert scene.config.scheme == jisph.get_scheme("flood")
    assert bed_pressure_error(scene, state) < 0.02
    check_containment(state, 1.0, scene.config.dr)
    assert sim.cg_failures == 0 and sim.rejected == 0
    assert max(sim.history["cg_residual"]) <= scene.config.cg_rtol * 1.0001


@pytest.mark.xfail(strict=True, reason=(
    "not met by the flood scheme: the fastest particle reaches 2.1e-2 sqrt(gH) at 1 s and "
    "2.9e-2 at 3 s (the surface row and the surface-wall corners; Brookshaw operator with the "
    "cut supports at P = 0), against the bound 1e-3 (issue 28; decisions.md D5)"))
def test_still_tank_stays_still(tank_run):
    """The fastest particle stays below 1e-3 sqrt(gH) all along the 3 s."""
    scene, sim, state = tank_run
    speed = np.linalg.norm(np.asarray(state.velocity), axis=1)[fluid_mask(state)]
    assert speed.max() < 1e-3 * sqrt_gh(0.5)
    assert max(sim.history["v_max"]) < 1e-3 * sqrt_gh(0.5)


def test_mass_is_exact(tank_run):
    scene, _, state = tank_run
    n0 = int(np.sum(fluid_mask(scene.state)))
    assert int(np.sum(fluid_mask(state))) == n0  # kinds never change: mass = n m exactly
    assert bool(np.all(np.asarray(state.active)))


def test_new_params_do_not_retrace():
    scene = jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2)
    sim = Simulation.from_scene(scene, chunk_steps=16)
    sim.advance(0.01)
    assert sim.trace_count == 1
    for beta, mu in [(0.90, 1e-3), (0.97, 5e-3)]:
        p = jisph.Params.create(beta=beta, mu=mu, u_ref=float(scene.params.u_ref))
        sim.advance(float(sim.state.time) + 0.01, params=p)
    assert sim.trace_count == 1


def test_float32_runs_and_keeps_its_dtype():
    scene = jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2, dtype="float32",
                                  cg_rtol=1e-5)
    sim = Simulation.from_scene(scene, chunk_steps=32)
    s = sim.advance(0.05)
    for leaf in (s.position, s.velocity, s.pressure, s.density, s.time, s.dt):
        assert leaf.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(s.position)))
    # same run in float64: the front agrees to round-off level of the solver tolerance
    s64 = Simulation.from_scene(jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2),
        chunk_steps=32).advance(0.05)
    f32 = jisph._scenes.front_position(s, 0.01)
    f64 = jisph._scenes.front_position(s64, 0.01)
    assert abs(f32 - f64) < 0.5 * 0.01


def test_too_large_a_step_is_rejected_and_retried_with_half_the_step():
    """The adaptive rule (decisions.md D6) pushed far past its stable factor (cfl = 5): steps
    that would move a particle past the list's reach are rejected and retried with half the
    Δt, loudly counted, and the run goes on, finite, to its target."""
    params = jisph.Params.create(cfl=5.0, u_ref=1.0)
    scene = jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2, params=params)
    sim = Simulation.from_scene(scene, chunk_steps=16)
    s = sim.advance(0.05)
    assert float(s.time) == pytest.approx(0.05)
    assert sim.rejected > 0
    assert np.all(np.isfinite(np.asarray(s.position)))
    assert len(sim.history["dt"]) == sim.steps  # a record per taken step, none per rejected


def test_too_large_a_step_stops_eq_10_with_last_good_state():
    """Eq. (10) has no rejection (the farmani2019 scheme): a step past the list's reach stops
    the run loudly and keeps its last good state."""
    scene = jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2, scheme="farmani2019",
                                  max_step_displacement=0.01)
    sim = Simulation.from_scene(scene, chunk_steps=16)
    with pytest.raises(jisph.SimulationError) as err:
        sim.advance(0.5)
    e = err.value
    assert e.code & jisph.Code.STEP_TOO_LARGE
    assert f"step {e.step}" in str(e) and "t = " in str(e)
    good = e.last_good
    assert np.all(np.isfinite(np.asarray(good.position)))
    assert int(good.step) == e.step


@pytest.mark.parametrize("kwargs, needle", [
    (dict(source="nope"), "scheme 'flood': source = 'nope'; allowed: relaxed, mixed"),
    (dict(laplacian="x"), "laplacian = 'x'"),
    (dict(dr=-0.01), "SceneConfig.dr must be > 0"),
    (dict(cg_maxiter=0), "SceneConfig.cg_maxiter must be >= 1"),
    (dict(wall_source="tangential"), "wall_source = 'tangential'; allowed: full"),
    (dict(wall_source="full", laplacian="projection", dummy_pressure="copy",
          free_surface="kernel", scheme="farmani2019", divergence_form="paper"),
     "divergence_form must be 'difference' with"),
    (dict(scheme="nope"), "unknown scheme 'nope'; allowed: flood, farmani2019"),
    (dict(shift=True), "unknown SceneConfig key(s) shift"),
])
def test_bad_config_names_the_problem(kwargs, needle):
    kwargs = dict(kwargs)
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        jisph.scene_config(kwargs.pop("dr", 0.01), **kwargs)


@pytest.mark.parametrize("kwargs, needle", [
    (dict(beta=1.2), "Params.beta must lie in"),
    (dict(mu=-1.0), "Params.mu must be >= 0"),
    (dict(cfl=0.0), "Params.cfl must be > 0"),
    (dict(rho0=float("nan")), "Params.rho0 must be finite"),
    (dict(beta="high"), "Params.beta must be a number"),
])
def test_bad_params_name_the_problem(kwargs, needle):
    with pytest.raises((ValueError, TypeError), match=needle):
        jisph.Params.create(**kwargs)


def test_time_step_rule(tank_run):
    """The adaptive rule in still water, where u_ref dominates: dt = cfl dr / u_ref (the
    acceleration bound 0.25 sqrt(h / g) is 7x longer)."""
    scene, sim, _ = tank_run
    dt = np.asarray(sim.history["dt"])
    expected = float(scene.params.cfl) * scene.config.dr / float(scene.params.u_ref)
    np.testing.assert_allclose(dt[1:-2], expected, rtol=1e-9)
    # 3 s is 3321.9 steps: the last 1.9 steps' worth is split evenly, not 3321 + a sliver
    assert 1.0 < (3.0 - dt[:-2].sum()) / expected < 2.0
    np.testing.assert_allclose(dt[-2:], 0.5 * (3.0 - dt[:-2].sum()), rtol=1e-9)
    assert math.isclose(sum(sim.history["dt"]), 3.0, rel_tol=1e-12)


def test_no_sliver_step_before_an_output(tank):
    """Outputs 1e-3 Δt past a whole number of steps: no step shorter than Δt/2, each output hit."""
    sim = Simulation.from_scene(tank, chunk_steps=16)
    expected = float(tank.params.cfl) * tank.config.dr / float(tank.params.u_ref)
    targets = [k * 7 * expected + 1e-3 * expected for k in (1, 2, 3)]
    for t in targets:
        assert math.isclose(float(sim.advance(t).time), t, rel_tol=1e-12)
    dt = np.asarray(sim.history["dt"])
    assert dt.min() >= 0.5 * expected * (1 - 1e-9), dt.min() / expected  # old rule: 1e-3 Δt
    assert len(dt) <= 3 * 9  # each interval of 7.001 Δt or 7 Δt: at most 8 whole steps + 1


def test_bed_guard_puts_back_and_counts():
    """A fluid particle below a sloped bed is put back onto its surface without velocity into
    the bed; one beyond an end-wall face is put back inside; both are counted; a particle
    above the bed and a wall particle are untouched."""
    from jisph._step import _bed_guard

    guard = ((0.0, 1.0, 2.0), (0.0, 0.1, 0.0), 0.0, 2.0)
    x = jnp.array([[0.5, 0.0], [-0.01, 0.3], [2.02, 0.3], [1.5, 0.2], [0.5, -0.02]])
    u = jnp.array([[0.0, -1.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, -1.0]])
    fluid = jnp.array([True, True, True, True, False])
    xn, un, n = _bed_guard(guard, x, u, fluid, 0.01)
    xn, un = np.asarray(xn), np.asarray(un)
    assert int(n) == 3
    assert xn[0, 1] == pytest.approx(0.05, abs=1e-4)  # onto the slope y = 0.1 x
    normal = np.array([-0.1, 1.0]) / math.sqrt(1.01)
    assert un[0] @ normal == pytest.approx(0.0, abs=1e-12)  # nothing left into the bed
    assert xn[1, 0] >= 0.0 and un[1, 0] == 0.0
    assert xn[2, 0] <= 2.0 and un[2, 0] == 0.0
    np.testing.assert_array_equal(xn[3:], np.asarray(x[3:]))  # above the bed; a wall particle
    np.testing.assert_array_equal(un[3:], np.asarray(u[3:]))


def test_normal_wall_source_drops_only_tangential_sliding():
    """`_operators.normal_divergence` on the bed rows of a tank with jittered fluid: a
    velocity along the bed gives the bed rows no source (the "full" divergence gives one), a
    velocity along the bed normal gives them exactly the full divergence."""
    from jisph import _operators as ops

    scene = jisph.still_tank(dr=0.05)
    st = scene.state
    rng = np.random.default_rng(1)
    fluid = np.asarray(st.kind) == int(jisph.Kind.FLUID)
    x = np.asarray(st.position).copy()
    x[fluid] += rng.uniform(-0.2, 0.2, (fluid.sum(), 2)) * 0.05
    n = len(x)
    idx = jnp.broadcast_to(jnp.arange(n), (n, n))
    h = float(scene.params.h_over_dr) * 0.05
    pr = ops.pairs(idx, jnp.asarray(x), h)
    m, rho = 1000.0 * 0.05**2, jnp.full((n,), 1000.0)
    normal = np.asarray(st.normal)
    bed = (np.asarray(st.kind) == int(jisph.Kind.WALL)) & np.isclose(normal[:, 1], -1.0)
    bed &= (x[:, 0] > 0.1) & (x[:, 0] < 0.9)  # away from the corners (mitred normals)
    assert bed.sum() >= 10
    for u, zero in (((1.0, 0.0), True), ((0.0, 1.0), False)):
        vel = jnp.asarray(np.where(fluid[:, None], u, 0.0))
        full = np.asarray(ops.divergence(pr, m, vel, rho))[bed]
        nrm = np.asarray(ops.normal_divergence(pr, m, vel, rho, jnp.asarray(normal)))[bed]
        assert np.max(np.abs(full)) > 1e-2
        if zero:
            assert np.max(np.abs(nrm)) < 1e-12 * np.max(np.abs(full))
        else:
            np.testing.assert_allclose(nrm, full, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shifting", [False, True])
def test_fluid_rows_skip_solids_and_change_nothing(shifting):
    """The fluid-only terms (viscosity, pressure gradient, wall guard, shifting) on the fluid
    rows alone give the same trajectory as on every row: to the last bit with the defaults;
    with shifting XLA fuses the shift differently and the positions differ by rounding
    (measured 4e-17 m after 120 steps)."""
    import dataclasses

    # (the static solid pairs need fluid rows: off in both, to compare the fluid rows alone)
    scene = jisph.column_collapse(a=0.05, dr=0.005, shifting=shifting, static_solid_pairs=False)
    n_fluid = int(np.sum(np.asarray(scene.state.kind) == int(jisph.Kind.FLUID)))
    assert scene.spec.fluid_rows == n_fluid < len(scene.state.kind)
    runs = []
    for rows in (n_fluid, None):
        s = dataclasses.replace(scene, spec=dataclasses.replace(scene.spec, fluid_rows=rows))
        sim = Simulation.from_scene(s, chunk_steps=32)
        state = sim.advance(0.06)
        runs.append((sim.steps, np.asarray(state.position), np.asarray(state.pressure)))
    assert runs[0][0] == runs[1][0] > 50
    if shifting:
        assert np.abs(runs[0][1] - runs[1][1]).max() < 1e-14
        assert np.abs(runs[0][2] - runs[1][2]).max() < 1e-9 * np.abs(runs[1][2]).max()
    else:
        assert np.array_equal(runs[0][1], runs[1][1])
        assert np.array_equal(runs[0][2], runs[1][2])
    moved = np.abs(runs[0][1] - np.asarray(scene.state.position)).max()
    assert moved > 0.005  # the column did collapse


def test_fluid_rows_refuse_fluid_after_the_solids():
    import dataclasses

    scene = jisph.column_collapse(a=0.05, dr=0.005)
    bad = dataclasses.replace(scene.spec, fluid_rows=scene.spec.fluid_rows - 1)
    with pytest.raises(ValueError, match="fluid_rows = 199.*particle 199 is active fluid"):
        jisph.Simulation(scene.config, bad, scene.state, scene.params)


def test_static_solid_pairs_give_the_same_trajectory_and_recover_from_overflow():
    """The solid-solid pairs found once (`_neighbors.SolidPairs`, the default) against the
    one-table step: the same steps and, to rounding (the PPE sums its terms in another order),
    the same positions and pressures; with too few fluid slots on the solid rows the chunk
    overflows, grows them, reruns, and still gives the same trajectory."""
    import dataclasses

    scene = jisph.column_collapse(a=0.05, dr=0.005)
    assert scene.config.static_solid_pairs
    off = dataclasses.replace(scene, config=dataclasses.replace(scene.config,
                                                                static_solid_pairs=False))
    runs = []
    for sc, squeeze in ((off, False), (scene, False), (scene, True)):
        sim = Simulation.from_scene(sc, chunk_steps=32)
        if squeeze:  # a third of the slots allocated: below what the collapse needs, and
            # one growth (x1.5) covers it, so the chunk recompiles once
            squeezed = [max(1, c // 3) for c in sim.solids.capacities]
            sim.solids = sim.solids.with_capacities(squeezed)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            state = sim.advance(0.06)
        grew = [w for w in caught if issubclass(w.category, jisph.CapacityWarning)]
        runs.append((sim.steps, np.asarray(state.position), np.asarray(state.pressure),
                     sim.solids, grew))
    (n0, x0, p0, s0, _), (n1, x1, p1, s1, g1), (n2, x2, p2, s2, g2) = runs
    assert s0 is None and s1 is not None and not g1
    assert len(s1.blocks) == 2  # the wall line and the dummies, each with its own slots
    assert g2 and "PAIR_OVERFLOW" in str(g2[0].message)
    assert all(c > q for c, q in zip(s2.capacities, squeezed))
    assert n0 == n1 == n2 > 50
    for x, p in ((x1, p1), (x2, p2)):
        assert np.abs(x - x0).max() < 1e-13
        assert np.abs(p - p0).max() < 1e-9 * np.abs(p0).max()
    assert np.abs(x0 - np.asarray(scene.state.position)).max() > 0.005  # it did collapse
