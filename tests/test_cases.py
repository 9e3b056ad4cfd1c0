"""Declarative cases: every case builds and runs, geometry is sound, bad input is refused with
a message naming the key, and an open end conserves the water it lets out."""

import pathlib

import numpy as np
import pytest

import jisph
from jisph import Simulation
from jisph import _geometry as geo
from jisph._cases import CaseError, available_cases, load_case
from jisph._state import Kind

DRAIN = pathlib.Path(__file__).parent / "data" / "drain.toml"
CASES = sorted(available_cases())


def test_no_case_file_sets_a_numerical_scheme_key():
    """Every case runs the default scheme (decisions.md D1): no case file in cases/ has a
    [scheme] section, a [solver] key that picks a stage, or the time-step factor; set-up keys
    (geometry, gate, open end, probes, resolution) are theirs."""
    import tomllib

    from jisph._cases import CASES_DIR, DEFAULTS
    from jisph._schemes import stage_names

    for path in sorted(CASES_DIR.glob("*.toml")):
        if path == DEFAULTS:
            continue
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
        assert "scheme" not in data, path
        assert not set(data.get("solver", {})) & (set(stage_names()) | {"bed_guard"}), path
        assert not set(data.get("physics", {})) & {"cfl", "beta", "source_relaxation",
                                                   "density_relaxation", "shift_coefficient",
                                                   "surface_width"}, path
        assert load_case(path.stem).build().config.scheme == jisph.get_scheme("flood")


def test_every_case_is_documented_and_every_data_file_used():
    """Each case has a description and a row in cases/README.md, and each file in cases/data
    is the data of some case (none orphaned, none missing: `load_case` checks they exist)."""
    from jisph._cases import CASES_DIR, DATA_DIR

    readme = (CASES_DIR / "README.md").read_text()
    used = set()
    for name, description in available_cases().items():
        assert description.strip(), name
        assert f"| `{name}.toml` |" in readme, name
        used |= {d["file"] for d in load_case(name)["outputs"]["data"]}
    assert used == {p.name for p in DATA_DIR.glob("*.csv")}


def test_a_resolution_that_does_not_fit_is_refused_before_allocating():
    """The particle count is estimated from the extent (within 3 % of the built scenes' at
    the cases' dr); over the machine's memory or the int32 index range it is refused with the
    count, the memory and the coarsest dr that fits, which itself passes."""
    gib = 1 << 30
    # 1e8 + 3 * 4 / 1e-4 particles, 7 kB each: 653 GiB; n(dr) = 64 GiB / 7 kB at 0.32 mm
    with pytest.raises(ValueError, match=r"dr = 0\.0001: about 1e\+08 particles \(1e\+08 "
                       r"fluid, 1\.2e\+05 wall and dummy\), which would take 653 GiB of "
                       r"memory at about 7 kB each; this machine has 64 GiB; allowed: dr >= "
                       r"0\.00032 m for this geometry") as e:
        geo.check_size(1.0, 4.0, 1e-4, memory=64 * gib)
    dr_min = float(str(e.value).rsplit(">= ", 1)[1].split()[0])
    assert geo.check_size(1.0, 4.0, dr_min * 1.01, memory=64 * gib) * geo.BYTES_PER_PARTICLE \
        < 64 * gib
    with pytest.raises(ValueError, match="int32 indices"):
        geo.check_size(1.0, 4.0, 1e-5, memory=1 << 60)
    for name in CASES:  # the cases' own resolutions fit a 4 GiB machine
        case = load_case(name)
        g = case["geometry"]
        area = sum((f["x1"] - f["x0"]) * f["level"] for f in g["fluid"])
        assert geo.check_size(area, 10.0, case.dr, memory=4 * gib) < 4 * gib / 7000, name
    with pytest.raises(CaseError, match=r"still_tank.toml: resolution.dr = 1e-09: about 5e\+17 "
                       "particles"):
        load_case("still_tank", dr=1e-9).build()
    with pytest.raises(ValueError, match="particles"):
        jisph.column_collapse(dr=1e-8)


@pytest.fixture(scope="module", params=CASES)
def built(request):
    case = load_case(request.param)
    return case, case.build()


def test_geometry_is_sound(built):
    case, scene = built
    g, dr = scene.geometry, case.dr
    fluid = g.position[g.kind == Kind.FLUID]
    bed = scene.info["bed"]
    # no fluid particle inside or within dr/2 of a wall
    dist, side = geo.segment_distance(fluid, bed)
    assert np.all(side > 0) and dist.min() >= 0.5 * dr * (1 - 1e-9)
    # fluid lattice spacing preserved: nearest neighbour at dr (±2 % where blocks are fitted)
    d = np.sqrt(((fluid[:300, None] - fluid[None]) ** 2).sum(-1))
    d[d == 0] = np.inf
    assert np.allclose(d.min(1), dr, rtol=0.02)
    # wall particles sit dr/2 inside the solid (up to dr/sqrt(2) at mitred corners), about dr
    # apart
    walls = g.position[g.kind == Kind.WALL]
    dw, sw = geo.segment_distance(walls, bed)
    assert np.all(sw < 0)
    assert np.all(dw > 0.5 * dr * (1 - 1e-6)) and np.all(dw < 0.5**0.5 * dr * (1 + 1e-6))
    assert np.median(dw) == pytest.approx(0.5 * dr, rel=1e-6)
    dd = np.sqrt(((walls[:, None] - walls[None]) ** 2).sum(-1))
    dd[dd == 0] = np.inf
    assert np.all(dd.min(1) > 0.5 * dr) and np.all(dd.min(1) < 1.3 * dr)
    # dummy lines complete: each dummy copies a wall particle, and a wall particle away from
    # the ends has its two dummies behind it along its normal
    dummies = np.nonzero(g.kind == Kind.DUMMY)[0]
    assert np.all(g.kind[g.mirror[dummies]] == Kind.WALL)
    counts = np.bincount(g.mirror[dummies], minlength=len(g.kind))
    wall_idx = np.nonzero(g.kind == Kind.WALL)[0]
    assert np.mean(counts[wall_idx] >= 2) > 0.9


def test_normals_on_slopes():
    case = load_case("ozmen_cagatay_2014", dr=0.025)
    g = case.build().geometry
    w = g.kind == Kind.WALL
    x, n = g.position[w], g.normal[w]
    up = (x[:, 0] > 1.45) & (x[:, 0] < 1.85)  # upstream face of the hump, slope 0.15
    down = (x[:, 0] > 1.95) & (x[:, 0] < 2.35)
    s = 0.075 / 0.5
    expect_up = np.array([s, -1.0]) / np.hypot(s, 1)  # into the solid, normal to the slope
    expect_dn = np.array([-s, -1.0]) / np.hypot(s, 1)
    assert up.sum() > 10 and down.sum() > 10
    assert np.allclose(n[up], expect_up, atol=1e-6)
    assert np.allclose(n[down], expect_dn, atol=1e-6)


def test_every_case_runs_a_few_steps(built):
    case, scene = built
    sim = Simulation.from_scene(scene, chunk_steps=4)
    st = sim.advance(4 * float(scene.state.dt) * 0.999)
    assert st.step >= 3
    assert np.all(np.isfinite(np.asarray(st.position)))
    assert np.all(np.isfinite(np.asarray(st.pressure)))
    assert sim.lost == 0


@pytest.mark.parametrize("over, match", [
    ({"resolution.dr": -0.01}, "resolution.dr = -0.01"),
    ({"t_end": 0.0}, "run.t_end = 0.0"),
    ({"beta": "high"}, "beta = 'high': expected a number"),
    ({"solver.viscosity": 1}, "viscosity = 1: expected true/false"),
    ({"nonsense": 1}, "override 'nonsense': no such key"),
    ({"physics.beta": 1.5}, r"beta must lie in \(0.0, 1.0\)"),
    ({"scheme.laplacian": "magic"}, "laplacian = 'magic'; allowed: projection, brookshaw"),
    ({"scheme.name": "nope"}, "unknown scheme 'nope'; allowed: flood, farmani2019"),
    ({"scheme.shifting": 1}, "scheme.shifting = 1: expected true/false"),
    ({"scheme.nope": 1}, r"override 'scheme.nope': no such key .*allowed in \[scheme\]: name, "
     "source"),
    ({"scheme.laplacian": "projection"}, "wall_source must be 'full' with laplacian='projection'"),
    ({"geometry.walls": "stairs"}, "geometry.walls = 'stairs'; allowed: 'fitted' or 'lattice'"),
    ({"outputs.front_tip": 0.02}, "override 'outputs.front_tip': no such key"),
    ({"outputs.probes": [[0.5]]}, r"outputs.probes\[0\] = \[0.5\]; allowed: a point \[x, y\]"),
    ({"outputs.probes": [[1.5, 0.1]]}, r"outputs.probes\[0\] = \[1.5, 0.1\]; allowed: a point "
     r"with x in \[0.0, 1.0\]"),
    ({"geometry.walls": "lattice", "geometry.pack": True},
     "geometry.pack = true needs geometry.walls = 'fitted'"),
])
def test_bad_overrides_name_the_key(over, match):
    with pytest.raises((CaseError, ValueError), match=match):
        load_case("still_tank", **over).build()


@pytest.mark.xfail(strict=True, reason=(
    "measured with the flood scheme: the probes read +2.4 % and +4.3 % of rho g (H - y) at "
    "0.1 s (+2.3 / +4.0 % at 0.5 s) when the samples fall every 0.02 s, and +1.2 / +1.7 % "
    "when they fall every 0.05 s: a step shortened to land on a sample reports the part of "
    "the pressure that restores density over a shorter Δt (decisions.md D2, docs/limitations.md)"))
def test_probes_read_hydrostatic_pressure_in_still_water():
    """A probe in the still tank reads rho g (H - y) within 2 %: in the water (0.5, 0.25) and on
    the side wall's surface (1.0, 0.1), where its kernel covers the fluid side only; a probe
    above the water is dry and reads 0."""
    probes = [[0.5, 0.25], [1.0, 0.1], [0.5, 0.59]]
    r = jisph.simulate(load_case("still_tank", t_end=0.1, **{"outputs.probes": probes}))
    ph = r.case["physics"]
    expect = ph["rho0"] * ph["g"] * (0.5 - np.array(probes)[:2, 1])
    assert r.probe_pressures.shape == (len(r.t), 3)
    np.testing.assert_allclose(r.probe_pressures[-1, :2], expect, rtol=0.02)
    assert np.all(r.probe_pressures[:, 2] == 0.0)
    np.testing.assert_allclose(r.probes, probes)


def test_pressure_data_are_compared_at_their_probe_in_scaled_units():
    """A "pressure" data set: T = t sqrt(g/H), P = p/(rho0 g H) at its probe, only P >= p_min
    (0.2): a probe series equal to the data gives no error, and the points compared are those
    of the impact and after (T >= 2.5), not the scatter about 0 before it."""
    import types

    from jisph._data import read_csv
    from jisph._validate import compare

    case = load_case("buchner_2002")
    d = read_csv("buchner_2002_pressure_P1_digitised_pysph.csv", required=("T", "P"))
    big_h, g, rho = 0.6, case["physics"]["g"], case["physics"]["rho0"]
    o = np.argsort(d["T"])
    t = d["T"][o] * np.sqrt(big_h / g)
    fake = types.SimpleNamespace(case=case, t=t, probes=np.array(case["outputs"]["probes"]),
                                 probe_pressures=(d["P"][o] * rho * g * big_h)[:, None])
    (cmp,) = compare(fake)
    keep = d["P"] >= 0.2
    assert cmp["kind"] == "pressure" and cmp["n"] == keep.sum() > 50
    assert cmp["max"] < 1e-12  # the series is the data
    assert np.all(cmp["t"] * np.sqrt(g / big_h) >= 2.5)


def _case_file(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, match", [
    ("[geometry]\nx_strat = 1.0\n", "unknown key geometry.x_strat"),
    ("[geometri]\n", r"unknown section \[geometri\]"),
    ("[geometry]\nwall_height = 'tall'\n", "expected a number"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 2.0, level = 0.2}]\n", "inside the channel"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, levl = 0.2}]\n", "unknown key 'levl'"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "bed = [{shape = 'polyline', points = [[0.2, 0.0], [0.1, 0.1], [0.3, 0.0]]}]\n",
     "function of x"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "bed = [{shape = 'rectangle', x0 = 0.2, x1 = 0.3, height = 0.1}]\n", "obstacle"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "bed = [{shape = 'circle'}]\n", "shape = 'circle'; allowed"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\ndata = [{file = 'x.csv', kind = 'force'}]\n", "kind = 'force'; allowed"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\ndata = [{file = 'buchner_2002_pressure_P1_digitised_pysph.csv', "
     "kind = 'pressure', H = 0.6}]\n", "kind 'pressure' needs probe"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\nprobes = [[1.0, 0.1]]\ndata = [{file = "
     "'buchner_2002_pressure_P1_digitised_pysph.csv', kind = 'pressure', probe = 1, H = 0.6}]\n",
     r"probe = 1; allowed: an index into outputs.probes \(0 to 0\)"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\ndata = [{file = 'martin_moyce_1952_surge_front.csv', kind = 'front', "
     "a = 0.05, H = 0.6}]\n", "H = 0.6; allowed: only with kind 'pressure', not 'front'"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\nprobes = [[1.0, 0.1]]\ndata = [{file = "
     "'buchner_2002_pressure_P1_digitised_pysph.csv', kind = 'pressure', probe = 0, H = 0.6, "
     "p_min = 0.0}]\n", r"p_min = 0.0; allowed: > 0"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\nprobes = [[1.0, 0.1]]\ndata = [{file = "
     "'buchner_2002_pressure_P1_digitised_pysph.csv', kind = 'pressure', probe = true, "
     "H = 0.6}]\n", "probe = True: expected an integer"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\ndata = [{file = 'martin_moyce_1952_surge_front.csv', kind = 'front', "
     "a = 0.05, still_level = 0.03}]\n", "still_level = 0.03 applies to kind 'profiles' only"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"
     "[outputs]\ndata = [{file = 'spheric_test5_janosi_2004_d38_profiles.csv', "
     "kind = 'profiles', still_level = -0.03}]\n", "still_level = -0.03 must be > 0"),
    ("[geometry\n", "not valid TOML"),
])
def test_bad_case_files_name_the_key_and_file(tmp_path, text, match):
    p = _case_file(tmp_path, text)
    with pytest.raises(CaseError, match=match) as e:
        load_case(p).build()
    assert "bad.toml" in str(e.value) or "override" in str(e.value)


def test_unknown_case_lists_the_known_ones():
    with pytest.raises(CaseError, match="unknown case 'ozmen'.*ozmen_cagatay_2014"):
        load_case("ozmen")


def test_open_end_conserves_the_water_it_lets_out():
    """Water slides down a slope and out of the open end; every fluid particle is either in
    the channel or counted as outflow (or as lost), nothing re-enters, nothing goes non-finite.
    Measured (wall guard along the wall normal): 154 of 168 particles leave by 1.5 s; a
    one-particle film of 14 still slides down the slope at 0.06-0.16 m/s (with μ = 0: a
    numerical wall friction), 166 have left by 8 s. Not all the water leaves in the time a
    default test can afford."""
    r = jisph.simulate(DRAIN)
    n0 = r.scene.geometry.n_fluid
    kind = np.asarray(r.state.kind)
    remaining = int(np.asarray(r.state.active)[kind == Kind.FLUID].sum())
    dr2 = r.case.dr**2
    assert np.isclose(r.outflow[-1] / dr2 + r.lost[-1] + remaining, n0)
    assert np.all(np.diff(r.outflow) >= 0)  # nothing re-enters
    assert r.outflow[-1] / dr2 >= 0.85 * n0
    assert np.all(np.isfinite(np.asarray(r.state.position)))
    x = np.asarray(r.state.position)[kind == Kind.FLUID]
    act = np.asarray(r.state.active)[kind == Kind.FLUID]
    assert np.all(x[act, 0] <= r.case["geometry"]["x_end"])
    assert np.all(x[~act, 1] < -0.05)  # the departed sit on the parking lattice below


def test_fluid_blocks_hold_exactly_their_volume():
    """Every particle has mass rho0 dr^2: a block holds round(level/dr) rows at spacing dr
    (stretching the lattice to fit would add or drop a row's volume), and a level that is not
    a multiple of dr is reported with the level the particles represent."""
    case = load_case("still_tank")
    g = case.build().geometry
    fluid = g.position[g.kind == Kind.FLUID]
    assert len(fluid) == round(1.0 / case.dr) * round(0.5 / case.dr)
    assert np.isclose(fluid[:, 1].max() + case.dr / 2, 0.5)
    from jisph._scenes import GeometryWarning

    with pytest.warns(GeometryWarning, match=r"level = 0.5 m is 16.67 dr.*represent 0.51 m"):
        load_case("still_tank", dr=0.03).build()


def test_all_the_water_leaves_without_the_tangential_wall_source():
    """The drain with the default scheme, whose wall rows take the PPE source along the wall
    normal only (`Scheme.wall_source = "normal"`, no numerical wall friction): every particle
    leaves through the open end, none is lost, the outflowed volume equals the initial
    volume."""
    r = jisph.simulate(load_case(DRAIN))
    assert r.scene.config.wall_source == "normal"
    n0 = r.scene.geometry.n_fluid
    kind = np.asarray(r.state.kind)
    assert int(np.asarray(r.state.active)[kind == Kind.FLUID].sum()) == 0
    assert r.lost[-1] == 0
    assert r.outflow[-1] == pytest.approx(n0 * r.case.dr**2, rel=1e-12)
    assert np.all(np.diff(r.outflow) >= 0)
    assert np.all(np.isfinite(np.asarray(r.state.position)))


def test_depth_data_are_measured_above_the_bed():
    """A "depth" table (CADAM's gauges) is a depth above the bed: calibration reads it as a
    level, depth + bed elevation (0.4 m at G13 on the bump's crest, 0 on the flat bed)."""
    from jisph._calibrate import case_data_points
    from jisph._data import read_csv

    case = load_case("cadam_bump")
    raw = read_csv("cadam_triangular_bump_gauges.csv", required=("t_s", "x_m", "h_m"))
    pts = case_data_points(case)
    for x_gauge, bed in ((28.5, 0.4), (19.5, 0.0)):
        keep = (raw["x_m"] == x_gauge) & (raw["h_m"] > 2 * case.dr)
        got = pts["level"][pts["x"] == x_gauge]
        np.testing.assert_allclose(np.sort(got), np.sort(raw["h_m"][keep] + bed), atol=1e-12)


def test_defaults_file_matches_the_code_defaults():
    """cases/defaults.toml states the same defaults as `Params.create`, `SceneConfig` and the
    default scheme: one value per default, checked here (issue 29)."""
    import dataclasses
    import inspect
    import tomllib

    from jisph._data import CASES_DIR
    from jisph._schemes import DEFAULT_SCHEME
    from jisph._state import Params
    from jisph._step import SceneConfig

    d = tomllib.loads((CASES_DIR / "defaults.toml").read_text())
    sig = inspect.signature(Params.create).parameters
    for key, value in d["physics"].items():
        assert key in sig, f"[physics] {key}: no such Params.create argument"
        assert sig[key].default == value, (
            f"[physics] {key} = {value!r}, Params.create's default {sig[key].default!r}")
    # every calibratable parameter has its default there, but u_ref (from the deepest block)
    # and gate_speed (from geometry.gate.speed)
    missing = set(sig) - set(d["physics"]) - {"cls", "u_ref", "gate_speed", "dtype"}
    assert not missing, f"[physics] lacks {sorted(missing)}"
    fields = {f.name: f for f in dataclasses.fields(SceneConfig)}
    for key, value in d["solver"].items():
        assert key in fields, f"[solver] {key}: no such SceneConfig field"
        assert fields[key].default == value, (
            f"[solver] {key} = {value!r}, SceneConfig's default {fields[key].default!r}")
    assert d["scheme"] == {"name": DEFAULT_SCHEME}


def _spray_above_the_box(lost_particles=None):
    """Koshizuka's open-topped tank, coarse, with one fluid particle put just under the top of
    the search box and moving up: it leaves the box in the first step."""
    import dataclasses

    import jax.numpy as jnp

    scene = load_case("koshizuka_1995", dr=0.0146).build()
    if lost_particles is not None:
        scene = dataclasses.replace(scene, config=dataclasses.replace(
            scene.config, lost_particles=lost_particles))
    st = scene.state
    i = int(np.nonzero(np.asarray(st.kind) == Kind.FLUID)[0][-1])
    top = scene.spec.origin[1] + scene.spec.box[1]
    x = np.asarray(st.position).copy()
    u = np.asarray(st.velocity).copy()
    x[i], u[i] = (0.1, top - 1e-4), (0.0, 1.0)
    st = dataclasses.replace(st, position=jnp.asarray(x), velocity=jnp.asarray(u))
    return Simulation.from_scene(dataclasses.replace(scene, state=st), chunk_steps=4), i


def test_spray_over_an_open_top_is_removed_counted_and_warned_about():
    """A closed tank has a parking lattice too (decisions.md D12): fluid that flies above the
    box's headroom is parked, counted in `lost` and warned about, and the run goes on; with
    `lost_particles = "stop"` the same particle stops the run with LEFT_DOMAIN."""
    from jisph._results import Code, SimulationError

    sim, i = _spray_above_the_box()
    t_end = 2 * float(sim.state.dt) * 0.999
    with pytest.warns(jisph.LostWarning, match="1 fluid particles lost"):
        st = sim.advance(t_end)
    assert sim.lost == 1
    kind, active = np.asarray(st.kind), np.asarray(st.active)
    assert not active[i]
    assert np.asarray(st.position)[i, 1] < 0.0  # on the parking lattice below the tank
    assert int(active[kind == Kind.FLUID].sum()) == int(np.sum(kind == Kind.FLUID)) - 1

    sim, i = _spray_above_the_box("stop")
    with pytest.raises(SimulationError) as err:
        sim.advance(t_end)
    assert err.value.code & Code.LEFT_DOMAIN


def test_a_friction_coefficient_turns_its_stage_on_in_the_settings():
    """physics.friction_coefficient > 0 traces the wall friction (D11), and the case's settings
    (which run.json and case.json write) say so; 0 leaves it off."""
    on = load_case("cadam_bump", **{"physics.friction_coefficient": 4.28e-3, "resolution.dr": 0.1})
    assert on["solver"]["wall_friction"] is True
    assert on.build().config.wall_friction
    assert load_case("cadam_bump")["solver"]["wall_friction"] is False


def test_the_tension_release_is_a_switch_or_a_name():
    """`scheme.clamp_negative_pressure` takes false, true or "surface_band" (decisions.md D22)
    from a case or an override; anything else is refused with what is allowed."""
    for value in (False, True, "surface_band"):
        case = jisph.load_case("buchner_2002", **{"scheme.clamp_negative_pressure": value})
        assert case["scheme"]["clamp_negative_pressure"] == value
    assert jisph.get_scheme("flood").clamp_negative_pressure is False  # not the default (D22)
    assert jisph.get_scheme("farmani2019").clamp_negative_pressure is False
    with pytest.raises(jisph.CaseError, match="clamp_negative_pressure = 'band'; allowed: "
                                              "true, false, 'surface_band'"):
        jisph.load_case("buchner_2002", **{"scheme.clamp_negative_pressure": "band"})
