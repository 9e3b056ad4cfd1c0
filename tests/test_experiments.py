"""Several experiments at once (issue 7): scenes of different particle counts stacked into one
padded layout, run through the ensemble path (`simulate_batch`) and calibrated together
through the vmapped rollout (`BatchRollout`), on one device and sharded over two.

The experiments are a small laboratory series: two column collapses in the same tank
(a = 0.05 m, a/dr = 7, tank 4a), columns 1a and 2a high (49 and 98 fluid particles, 253 and
302 in all).
"""

import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import Simulation
from jisph import _calibrate as C
from jisph._layout import stack_scenes
from jisph._scenes import list_cutoff
from conftest import run_on_two_host_devices

A = 0.05
DR = A / 7
RATIOS = (1.0, 2.0)
# observation times common to both schedules: multiples of 20 fixed steps of 5e-4 s (so each
# member's own rollout takes the very steps of the batch: the union schedule is the same)
T_OBS = ((0.02, 0.04), (0.03, 0.04))
KW = {"dt_max": 5e-4, "level_width": 2.0, "cg_rtol": 1e-10}
BETA_TRUE, MU_TRUE = 0.94, 0.1


def scenes():
    return [jisph.column_collapse(a=A, height_ratio=r, dr=DR, tank_length=4 * A)
            for r in RATIOS]


def stations():
    return np.arange(0.5 * DR, 4 * A, 2 * DR)


def observations():
    x = stations()
    return [(np.repeat(ts, len(x)), np.tile(x, len(ts))) for ts in T_OBS]


def test_padded_layout_keeps_every_experiment_and_isolates_the_padding():
    sc = scenes()
    batch = stack_scenes(sc)
    n = [int(s.state.position.shape[0]) for s in sc]
    assert batch.state.position.shape == (2, max(n), 2)
    assert list(batch.n_fluid) == [49, 98] and batch.fluid_slots == 98
    r_cut = list_cutoff(sc[0].params, sc[0].config)
    lo = np.asarray(batch.spec.origin)
    hi = lo + np.asarray(batch.spec.box)
    for i, s in enumerate(sc):
        own = batch.member(i)
        for f in ("position", "velocity", "pressure", "density", "rho_ref", "kind", "active",
                  "normal"):
            np.testing.assert_array_equal(np.asarray(getattr(own, f)),
                                          np.asarray(getattr(s.state, f)), err_msg=f)
        # mirrors: every dummy of the layout copies the wall particle it copied before
        kind = np.asarray(batch.state.kind[i])
        mirror = np.asarray(batch.state.mirror[i])
        idx = batch.index[i]
        dummies = kind == int(jisph.Kind.DUMMY)
        assert np.all(kind[mirror[dummies]] == int(jisph.Kind.WALL))
        inv = np.full(len(kind), -1)
        inv[idx] = np.arange(len(idx))
        np.testing.assert_array_equal(inv[mirror[idx]], np.asarray(s.state.mirror))
        # padding: inactive fluid, inside the search box, farther than the list cutoff from
        # every other particle
        pad = np.setdiff1d(np.arange(len(kind)), idx)
        assert len(pad) == max(n) - n[i]
        pos = np.asarray(batch.state.position[i])
        assert np.all(kind[pad] == int(jisph.Kind.FLUID))
        assert not np.any(np.asarray(batch.state.active[i])[pad])
        assert np.all((pos >= lo) & (pos < hi))
        if len(pad):
            d = np.linalg.norm(pos[pad][:, None] - pos[None], axis=-1)
            d[np.arange(len(pad)), pad] = np.inf
            assert d.min() > r_cut


def test_experiments_with_different_solver_settings_are_refused():
    a = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A)
    b = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A, viscosity=False)
    with pytest.raises(ValueError, match="viscosity = True vs False"):
        stack_scenes([a, b])
    c = jisph.column_collapse(a=A, dr=DR / 2, tank_length=4 * A)
    with pytest.raises(ValueError, match="dr = "):
        stack_scenes([a, c])
    with pytest.raises(ValueError, match="2 experiments need a list of 2 data sets"):
        C.Objective([a, a], ([0.02], [0.05], [0.05]), parameters=("beta",))


def test_simulate_batch_over_experiments_matches_separate_runs():
    sc = scenes()
    batch = stack_scenes(sc)
    res = jisph.simulate_batch(batch, t_end=0.05, chunk_steps=16)
    assert res.trace_count == 1 and all(res.ok)
    for i, s in enumerate(sc):
        sim = Simulation.from_scene(s, chunk_steps=16)
        ref = sim.advance(0.05)
        got = batch.member(i, res.states)
        assert int(got.step) == int(ref.step)
        for f in ("position", "velocity", "pressure"):
            a, b = np.asarray(getattr(got, f)), np.asarray(getattr(ref, f))
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6 * np.max(np.abs(b)),
                                       err_msg=f"experiment {i} {f}")


@pytest.fixture(scope="module")
def series():
    """Synthetic measurements of both experiments at β = 0.94, μ = 0.1 Pa·s, and the
    objectives over each experiment alone and over both."""
    sc = scenes()
    truth = sc[0].params.replace(beta=jnp.asarray(BETA_TRUE), mu=jnp.asarray(MU_TRUE))
    obs = observations()
    data = []
    for s, (t, x) in zip(sc, obs):
        p = s.params.replace(beta=truth.beta, mu=truth.mu)
        y, _ = C.Rollout(s, t, x, params=p, **KW).run(p)
        data.append((t, x, y))
    start = {"beta": 0.86, "mu": 1.0}
    built = {}

    def objective(which):
        if which not in built:
            built[which] = _objective(which)
        return built[which]

    def _objective(which):
        if which == "both":
            return C.Objective(sc, data, parameters=("beta", "mu"), checkpoint="none",
                               rollout_kwargs={"dt_max": KW["dt_max"], "cg_rtol": 1e-10})
        return C.Objective(sc[which], data[which], parameters=("beta", "mu"),
                           checkpoint="none", rollout_kwargs=KW)

    return {"scenes": sc, "data": data, "start": start, "objective": objective}


@pytest.mark.slow  # compiles two more objectives, about 45 s
def test_joint_objective_is_the_pooled_loss_of_the_experiments(series):
    """Loss and gradient over both experiments equal the point-weighted mean of the single
    experiments' (1e-6 relative, float64), and a second evaluation does not recompile."""
    both = series["objective"]("both")
    loss, grad, levels, info = both.evaluate(series["start"])
    assert np.asarray(info.code).shape == (2,) and not np.any(np.asarray(info.code))
    singles = [series["objective"](i).evaluate(series["start"]) for i in (0, 1)]
    m = np.array([len(d[2]) for d in series["data"]], float)
    pooled = float(np.dot(m, [s[0] for s in singles]) / m.sum())
    print({"loss": loss, "pooled": pooled, "grad": grad,
           "singles": [s[1] for s in singles]})
    assert loss == pytest.approx(pooled, rel=1e-6)
    for name in ("beta", "mu"):
        gs = np.array([s[1][name] for s in singles])
        g = float(np.dot(m, gs) / m.sum())
        # the comparison can tell the pooled gradient from either experiment's alone (measured:
        # beta -5.0e-8 and -1.3e-7, mu 1.7e-8 and 3.8e-8), far beyond its 1e-6 tolerance
        assert np.all(np.abs(gs - g) > 0.1 * abs(g)), (name, gs, g)
        assert grad[name] == pytest.approx(g, rel=1e-6), name
    split = both.rollout.member_levels(levels)
    for i in (0, 1):
        np.testing.assert_allclose(split[i], singles[i][2], rtol=1e-9, atol=1e-12)
    both.evaluate({"beta": 0.9, "mu": 0.5})
    assert both._vg._cache_size() == 1


@pytest.mark.slow  # with the fixture it needs, about 70 s
def test_joint_twin_calibration_recovers_beta_and_mu(series):
    both = series["objective"]("both")
    res = both.calibrate("gauss-newton", steps=12, progress=False, start=series["start"])
    print(res.values, res.evaluations, res.misfit_before, res.misfit_after)
    assert abs(res.values["beta"] - BETA_TRUE) < 0.005
    assert abs(res.values["mu"] / MU_TRUE - 1.0) < 0.10
    assert res.misfit_after < 0.01 * res.misfit_before


CHILD = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import jisph
    from jisph import _calibrate as C
    cfg = json.loads(sys.argv[1])
    assert len(jax.local_devices()) == 2
    sc = [jisph.column_collapse(a=cfg["a"], height_ratio=r, dr=cfg["dr"],
                                tank_length=4 * cfg["a"]) for r in cfg["ratios"]]
    data = [tuple(np.asarray(v) for v in d) for d in cfg["data"]]
    obj = C.Objective(sc, data, parameters=("beta", "mu"), checkpoint="none",
                      rollout_kwargs={"dt_max": cfg["dt_max"], "cg_rtol": 1e-10})
    loss, grad, levels, info = obj.evaluate(cfg["start"])
    ro = obj.rollout
    devices = sorted({str(s.device) for s in ro.state.position.addressable_shards})
    member_devices = [str(s.device) for s in ro.state.position.addressable_shards
                      for _ in range(s.data.shape[0])]
    print(json.dumps(dict(loss=loss, grad=grad, levels=np.asarray(levels).tolist(),
                          devices=devices, member_devices=member_devices,
                          spec=str(ro.state.position.sharding.spec))))
""")


@pytest.mark.slow  # two host devices in a subprocess (about 55 s)
def test_joint_objective_sharded_over_two_devices(series):
    both = series["objective"]("both")
    loss, grad, levels, _ = both.evaluate(series["start"])
    cfg = dict(a=A, dr=DR, ratios=RATIOS, dt_max=KW["dt_max"], start=series["start"],
               data=[[np.asarray(v).tolist() for v in d] for d in series["data"]])
    info = run_on_two_host_devices(CHILD, cfg)
    print({k: info[k] for k in ("loss", "grad", "devices", "member_devices", "spec")})
    assert len(info["devices"]) == 2  # one experiment on each device
    assert sorted(info["member_devices"]) == info["devices"]
    assert "batch" in info["spec"]
    assert info["loss"] == pytest.approx(loss, rel=1e-6)
    for name in ("beta", "mu"):
        assert info["grad"][name] == pytest.approx(grad[name], rel=1e-6), name
    np.testing.assert_allclose(info["levels"], levels, rtol=1e-6, atol=1e-9)
