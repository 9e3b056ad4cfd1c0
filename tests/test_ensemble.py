"""Batched ensembles (issue 7): one compile for a vmap over Params, the same results as separate
runs, sharding over two (host) devices, a failing member reported without disturbing the others,
and overflow recovery for the whole batch."""

import textwrap
import warnings

import jax
import numpy as np
import pytest

import jisph
from jisph import Simulation
from conftest import run_on_two_host_devices
from jisph._ensemble import (Ensemble, grid_points, params_grid, process_slice,
                             simulate_batch, stack_params, unstack_params)

BETAS = [0.62, 0.66, 0.70, 0.74]  # around the flood scheme's 0.7 (decisions.md D5)
T_END = 0.05
CHUNK = 32
SCENE = dict(a=0.05, dr=0.01, tank_length=0.2)  # 200 particles (50 fluid), 50 steps to 0.05 s


def scene():
    return jisph.column_collapse(**SCENE)


def close(member, ref, rtol=1e-6):
    """Positions, velocities and pressures agree to rtol relative to each field's scale."""
    for f in ("position", "velocity", "pressure"):
        a, b = np.asarray(getattr(member, f)), np.asarray(getattr(ref, f))
        scale = max(np.max(np.abs(b)), 1e-30)
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale, err_msg=f)
    assert int(member.step) == int(ref.step)
    assert float(member.time) == pytest.approx(float(ref.time), rel=1e-12)


@pytest.fixture(scope="module")
def references():
    """Four separate single runs (`Simulation`), one per β, each from the scene's initial
    state. They share one `Simulation` object only so that its compiled chunk is reused (the
    same initial neighbour list object keeps the jit cache warm; a fresh Simulation per run
    would compile four times)."""
    sc = scene()
    sim = Simulation.from_scene(sc, chunk_steps=CHUNK)
    nbrs0 = sim.nbrs
    out = []
    for beta in BETAS:
        p = jisph.Params.create(beta=beta, u_ref=float(sc.params.u_ref))
        sim.state, sim.nbrs = sc.state, nbrs0
        sim.history = {k: [] for k in sim.history}
        final = sim.advance(T_END, params=p)
        out.append((final, dict(history=dict(sim.history))))
    assert sim.trace_count == 1 and not sim.reallocations
    return out


def test_params_grid_and_stacking():
    base = jisph.Params.create(u_ref=0.5)
    batch = params_grid(base, beta=[0.9, 0.95], mu=[1e-3, 2e-3, 3e-3])
    assert batch.beta.shape == (6,)
    pts = grid_points(beta=[0.9, 0.95], mu=[1e-3, 2e-3, 3e-3])
    np.testing.assert_allclose(np.asarray(batch.beta), [p["beta"] for p in pts])
    np.testing.assert_allclose(np.asarray(batch.mu), [p["mu"] for p in pts])
    assert np.all(np.asarray(batch.u_ref) == 0.5)
    back = unstack_params(batch)
    assert float(back[4].beta) == 0.95 and float(back[4].mu) == pytest.approx(2e-3)
    again = stack_params(back)
    assert all(np.array_equal(np.asarray(getattr(again, f)), np.asarray(getattr(batch, f)))
               for f in ("beta", "mu", "cfl"))
    local, idx = process_slice(batch, process_index=1, process_count=4)
    assert idx.tolist() == [1, 5] and np.allclose(np.asarray(local.mu), [2e-3, 3e-3])
    with pytest.raises(ValueError, match="Params.beta must lie in"):
        params_grid(base, beta=[0.9, 1.2])
    with pytest.raises(ValueError, match="unknown Params fields"):
        params_grid(base, betta=[0.9])


def test_vmap_over_four_betas_compiles_once_and_matches_single_runs(references):
    sc = scene()
    batch = params_grid(sc.params, beta=BETAS)
    ens = Ensemble(sc, batch, chunk_steps=CHUNK, devices=[jax.devices()[0]])
    res = ens.advance(T_END)
    assert res.trace_count == 1
    assert res.ok.all() and not res.codes.any()
    for i, (ref, sim) in enumerate(references):
        close(res.member(i), ref)
        assert res.history[i]["cg_iterations"] == sim["history"]["cg_iterations"]
        np.testing.assert_allclose(res.history[i]["time"], sim["history"]["time"], rtol=1e-12)
    # a new target on the same ensemble reuses the compiled chunk
    ens.advance(T_END + 0.01)
    assert ens.trace_count == 1


CHILD = textwrap.dedent("""
    import json, os, sys
    import numpy as np
    import jax
    import jisph
    from jisph._ensemble import Ensemble, params_grid
    assert len(jax.devices()) == 2, jax.devices()
    cfg = json.loads(sys.argv[1])
    sc = jisph.column_collapse(**cfg["scene"])
    ens = Ensemble(sc, params_grid(sc.params, beta=cfg["betas"]), chunk_steps=cfg["chunk"])
    res = ens.advance(cfg["t_end"])
    x = ens.device_state.position
    shard_devices = sorted({str(s.device) for s in x.addressable_shards})
    np.savez(cfg["out"], position=np.asarray(res.states.position),
             velocity=np.asarray(res.states.velocity), pressure=np.asarray(res.states.pressure),
             step=np.asarray(res.states.step), time=np.asarray(res.states.time))
    print(json.dumps(dict(trace_count=res.trace_count, shard_devices=shard_devices,
                          member_devices=res.member_devices, sharding=str(x.sharding),
                          spec=str(x.sharding.spec), ok=res.ok.tolist())))
""")


# two host devices in a subprocess (about 30 s)
def test_sharded_ensemble_over_two_devices_matches_single_runs(references, tmp_path):
    out = tmp_path / "members.npz"
    cfg = dict(scene=SCENE, betas=BETAS, chunk=CHUNK, t_end=T_END, out=str(out))
    info = run_on_two_host_devices(CHILD, cfg)
    assert info["trace_count"] == 1
    assert len(info["shard_devices"]) == 2, info  # the batch lives on both devices
    assert sorted(set(info["member_devices"])) == info["shard_devices"]
    assert info["member_devices"].count(info["shard_devices"][0]) == 2
    assert "batch" in info["spec"]
    assert all(info["ok"])
    got = np.load(out)
    for i, (ref, _) in enumerate(references):
        member = jisph.ParticleState(**{f: getattr(ref, f) for f in (
            "rho_ref", "density", "kind", "active", "mirror", "normal", "dt")},
            position=got["position"][i], velocity=got["velocity"][i],
            pressure=got["pressure"][i], step=got["step"][i], time=got["time"][i])
        close(member, ref)


def test_failing_member_is_reported_and_others_are_unaffected(references):
    """u_ref = 0.01 m/s makes member 1 exceed its blow-up speed (20 u_ref) within a few steps
    (the adaptive rule rescues a too large cfl by rejected steps, so that no longer fails);
    the three others finish exactly as their separate runs."""
    sc = scene()
    u_ref = float(sc.params.u_ref)
    members = [jisph.Params.create(beta=BETAS[0], u_ref=u_ref),
               jisph.Params.create(beta=BETAS[1], u_ref=0.01),
               jisph.Params.create(beta=BETAS[2], u_ref=u_ref),
               jisph.Params.create(beta=BETAS[3], u_ref=u_ref)]
    ens = Ensemble(sc, members, chunk_steps=CHUNK, devices=[jax.devices()[0]])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = ens.advance(T_END)
    assert res.ok.tolist() == [True, False, True, True]
    err = res.errors[1]
    assert isinstance(err, jisph.SimulationError)
    assert err.code & (jisph.Code.STEP_TOO_LARGE | jisph.Code.BLOW_UP | jisph.Code.NONFINITE)
    assert "member 1" in str(err) and "u_ref = 0.01" in str(err) and f"step {err.step}" in str(err)
    assert np.all(np.isfinite(np.asarray(err.last_good.position)))
    assert int(res.states.step[1]) == err.step and float(res.states.time[1]) < T_END
    assert any("member 1" in str(w.message) for w in caught)
    assert "member 1" in res.summary() and "member 0: OK" in res.summary()
    for i in (0, 2, 3):
        close(res.member(i), references[i][0])
    # asked to: the first stop is raised (the same compiled chunk, from t = 0 again)
    ens.reset()
    ens.stop_on_error = True
    with pytest.raises(jisph.SimulationError, match="member 1"):
        ens.advance(T_END)
    assert ens.trace_count == 1


def test_pair_overflow_grows_for_all_members_and_reruns(references):
    """A pair table too small for the scene overflows; it is grown (loudly) and every member
    continues from its last good state: same results as the separate runs."""
    sc = scene()
    batch = params_grid(sc.params, beta=BETAS[:2])
    ens = Ensemble(sc, batch, chunk_steps=CHUNK, devices=[jax.devices()[0]], pair_capacity=14)
    with pytest.warns(jisph.CapacityWarning, match="capacities"):
        res = ens.advance(T_END)
    assert res.reallocations and res.trace_count == 1 + len(res.reallocations)
    assert not res.codes.any()  # the CG of an overflowed (rerun) step is not reported
    assert ens.pair_capacity > 14
    for i in range(2):
        close(res.member(i), references[i][0])


def test_bad_batches_name_the_problem():
    sc = scene()
    with pytest.raises(ValueError, match="h/dr exceeds"):
        simulate_batch(sc, params_grid(sc.params, h_over_dr=[1.2, 1.5]), T_END)
    with pytest.raises(ValueError, match="a Params batch has leaves of one shape"):
        Ensemble(sc, jisph.Params(**{**{f: sc.params.beta[None].repeat(2) for f in (
            "beta", "mu", "rho0", "g", "cfl", "h_over_dr", "eta_over_h", "surface_width",
            "source_relaxation", "u_ref", "density_relaxation", "gate_speed",
            "friction_coefficient")},
            "shift_coefficient": sc.params.beta[None]}))
