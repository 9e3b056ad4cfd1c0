"""Gradient calibration of β and μ (issue 4): smooth level, differentiable rollout, gradients
against central differences, checkpointing policies, a twin experiment, the tutorial notebook,
and (slow) the SPHERIC Test 5 calibration.

The default tests share one small column collapse (a = 0.05 m, a/dr = 7: 98 fluid and 302
particles in all, 183 fixed steps to t = 0.1 s) and compile its rollout once per use.
The twin experiment uses μ = 0.1 Pa·s, not water's 1e-3: see `test_twin_experiment`.
Measured figures are in benchmarks/results/ (identifiability, gradient_cost, calibrate_spheric).
"""

import json
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import _calibrate as C
from jisph import _geometry as geo

A = 0.05
DR = A / 7
T_OBS = (0.1 / 3, 0.2 / 3, 0.1)
# cg_rtol 1e-10 so that the finite differences resolve the gradient (not the CG tolerance)
KW = {"dt_max": 5.5e-4, "level_width": 2.0, "cg_rtol": 1e-10}
BETA_TRUE, MU_TRUE = 0.94, 0.1
BETA0, MU0 = 0.86, 10 * MU_TRUE
ROOT = pathlib.Path(__file__).resolve().parent.parent


class _Particles:
    def __init__(self, position):
        self.position = jnp.asarray(position)
        self.kind = jnp.zeros(len(position), jnp.int32)
        self.active = jnp.ones(len(position), bool)


# -- smooth level -----------------------------------------------------------------------------

def test_smooth_level_is_exact_on_a_flat_layer():
    dr, length, depth = 0.01, 0.5, 0.1
    x = np.linspace(0.0, length, 501)  # end walls included
    layer = _Particles(geo.lattice_block(0.0, length, 0.0, depth, dr))
    for w in (1.0, 1.2, 2.0):
        lv = np.asarray(C.smooth_level(layer, x, dr, (0.0, length), width=w))
        assert np.max(np.abs(lv - depth)) < 1e-12, w
    # off the columns: exact in the interior for integer w/dr (partition of unity), not for 1.2
    pts = geo.lattice_block(0.0, length, 0.0, depth, dr)
    pts = pts[pts[:, 0] + 0.3 * dr < length] + np.array([0.3 * dr, 0.0])
    inner = (x > 0.1) & (x < 0.4)
    errs = {}
    for w in (1.0, 1.2, 2.0):
        lv = np.asarray(C.smooth_level(_Particles(pts), x, dr, (0.0, length), width=w))
        errs[w] = float(np.max(np.abs(lv[inner] - depth)) / depth)
    assert errs[1.0] < 1e-12 and errs[2.0] < 1e-12
    assert 1e-3 < errs[1.2] < 5e-3  # documented: 0.26 %


def test_smooth_level_gradient_is_finite_at_coincident_points():
    def lv(px):
        return C.LevelGauge(0.01, (0.0, 1.0)).level(jnp.asarray([0.5, 0.52]), px,
                                                    jnp.ones_like(px)).sum()

    g = jax.grad(lv)(jnp.asarray([0.5, 0.52, 0.51]))  # stations exactly on particles
    assert np.all(np.isfinite(np.asarray(g)))


def test_schedule_lands_on_the_observation_times():
    dts, obs = C.schedule(0.0, [0.0, 0.01, 0.025], 0.004)
    assert len(dts) == 3 + 4 and np.all(dts <= 0.004 + 1e-15)
    assert np.cumsum(dts)[2] == pytest.approx(0.01, abs=1e-15)
    assert np.sum(dts) == pytest.approx(0.025, abs=1e-15)
    assert obs.tolist() == [3, 3, 1, 3, 3, 3, 2]  # t = 0 is the start state: no step
    with pytest.raises(ValueError, match="increasing"):
        C.schedule(0.0, [0.01, 0.01], 0.004)


def test_overturned_parts_of_a_profile_are_masked():
    x = np.array([0.0, 1.0, 2.0, 3.0, 2.5, 2.2, 2.8, 4.0, 5.0])
    m = C.overturned(x)
    assert m.tolist() == [False, False, False, True, True, True, True, False, False]
    assert not C.overturned(np.arange(6.0)).any()
    d = C.spheric_test5_data()
    assert len(d["t"]) == 401 and set(d["k"]) == set(range(1, 9))  # 97 of 498 dropped


def test_hard_rule_refuses_beta():
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A, free_surface="hard")
    with pytest.raises(ValueError, match="zero almost everywhere"):
        C.Objective(scene, ([0.05], [0.1], [0.05]), parameters=("beta", "mu"))


def test_kernel_surface_refuses_beta():
    """β has no effect without free-surface detection: refused, not a silent zero gradient."""
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A, laplacian="projection",
                                  free_surface="kernel", dummy_pressure="copy",
                                  wall_source="full")
    with pytest.raises(ValueError, match="beta has no effect"):
        C.Objective(scene, ([0.05], [0.1], [0.05]), parameters=("beta", "mu"))


def test_rollout_raises_on_overflow():
    """Tables are not grown inside a differentiable rollout: an overflow must raise."""
    scene = jisph.column_collapse(a=0.03, dr=0.01, tank_length=0.12)
    with pytest.raises(C.RolloutError, match="PAIR_OVERFLOW"):
        C.rollout(scene, scene.params, [0.004], [0.02], dt_max=1e-3, capacity_factor=0.5)


# -- the shared small column collapse ---------------------------------------------------------

@pytest.fixture(scope="module")
def twin():
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A)
    truth = scene.params.replace(beta=jnp.asarray(BETA_TRUE), mu=jnp.asarray(MU_TRUE))
    x = np.arange(0.5 * DR, 4 * A, 2 * DR)
    t = np.repeat(T_OBS, len(x))
    xx = np.tile(x, len(T_OBS))
    ro = C.Rollout(scene, t, xx, checkpoint="none", params=truth, **KW)
    y, _ = ro.run(truth)
    start = truth.replace(beta=jnp.asarray(BETA0), mu=jnp.asarray(MU0))
    objectives = {}

    def objective(checkpoint):
        if checkpoint not in objectives:
            objectives[checkpoint] = C.Objective(scene, (t, xx, y), start, ("beta", "mu"),
                                                 checkpoint=checkpoint, rollout_kwargs=KW)
        return objectives[checkpoint]

    def loss(beta, mu):
        lv, _ = ro.run(start.replace(beta=jnp.asarray(beta), mu=jnp.asarray(mu)))
        return float(np.mean((lv - y) ** 2))

    return {"scene": scene, "ro": ro, "y": y, "objective": objective, "loss": loss,
            "evaluated": {}}


def test_secant_jacobian_tends_to_the_tangents_and_gauss_newton_descends_with_it(twin):
    """`Objective.secant_jacobian` (D16) is the forward-mode Jacobian as its step goes to 0
    (one-sided: an O(h) error), and Gauss-Newton with `secant_step` lowers the twin misfit
    (its trials judged on one forward run each)."""
    obj = twin["objective"]("none")
    theta = obj.theta({})
    loss, r, jac, _, _ = obj.residual_jacobian(theta)
    loss_r, r_r, _, _ = obj.residuals(theta)
    assert loss_r == pytest.approx(loss, rel=1e-12)
    for name in ("beta", "mu"):
        errs = []
        for h in (1e-4, 1e-5):
            sec = obj.secant_jacobian(theta, r_r, step=h)[name]
            errs.append(np.linalg.norm(sec - jac[name]) / np.linalg.norm(jac[name]))
        print(name, errs)
        assert errs[1] < 1e-3, (name, errs)
    # the central secant's error is O(h²), the one-sided one's O(h): measured at h = 1e-5 in
    # μ 1.0e-8 against 5.0e-6 (at 1e-4 both straddle a switch: 2.7e-3 and 5.4e-3)
    fwd, cen = (np.linalg.norm(obj.secant_jacobian(theta, r_r, step=1e-5, scheme=s)["mu"]
                               - jac["mu"]) / np.linalg.norm(jac["mu"])
                for s in ("forward", "central"))
    print("mu at h = 1e-5: forward", fwd, "central", cen)
    assert cen < 0.1 * fwd, (fwd, cen)
    with pytest.raises(ValueError, match="secant = 'backward'"):
        C.Objective(twin["scene"], (np.zeros(1), np.zeros(1), np.zeros(1)), parameters=("mu",),
                    secant_step=0.5, secant="backward")
    with pytest.raises(ValueError, match="secant_step = -1"):
        C.Objective(twin["scene"], (np.zeros(1), np.zeros(1), np.zeros(1)), parameters=("mu",),
                    secant_step=-1)
    sec_obj = C.Objective(twin["scene"], (obj.t, obj.x, obj.y), obj.params0, ("beta", "mu"),
                          checkpoint="none", rollout_kwargs=KW, secant_step=0.05)
    res = sec_obj.calibrate("gauss-newton", steps=2, progress=False)
    print(res.values, res.misfit_before, res.misfit_after)
    assert res.misfit_before == pytest.approx(math.sqrt(loss), rel=1e-9)
    assert res.misfit_after < 0.5 * res.misfit_before


def _evaluate(twin, checkpoint):
    if checkpoint not in twin["evaluated"]:
        twin["evaluated"][checkpoint] = twin["objective"](checkpoint).evaluate()
    return twin["evaluated"][checkpoint]


@pytest.mark.xfail(strict=True, reason=(
    "measured with the flood scheme at the twin's start beta = 0.86: the central differences "
    "in beta do not converge in h (7.87e-7 at h = 1e-5, 6.71e-7 at 5e-6; reverse mode 4.51e-7): "
    "the loss has a kink within 1e-5 in beta (a switch in the surface band's max over the "
    "neighbours or in the exterior weight's max(., 0)), where beta's whole effect is small. "
    "mu agrees (2.685e-6 against 2.687e-6); on the collapse of test_gradients.py at beta = "
    "0.94 reverse mode and differences agree to 2e-6 in both"))
def test_gradients_match_central_differences(twin):
    obj = twin["objective"]("none")
    assert obj.rollout.n_steps >= 50
    loss, grad, _, info = _evaluate(twin, "none")
    assert loss == pytest.approx(twin["loss"](BETA0, MU0), rel=1e-12)  # the same function
    # particles cross the free-surface threshold during the rollout: measured, not assumed
    n_partial, n_flipped = np.asarray(info.n_partial), np.asarray(info.n_flipped)
    print({"steps": obj.rollout.n_steps, "steps with 0 < s < 1": int(np.sum(n_partial > 0)),
           "particle-steps with 0 < s < 1": int(np.sum(n_partial)),
           "classification changes": int(np.sum(n_flipped))})
    assert int(np.sum(n_partial)) > 0 and int(np.sum(n_flipped)) > 0
    f = twin["loss"]
    fd = {}
    for hb in (1e-5, 5e-6):
        fd[("beta", hb)] = (f(BETA0 + hb, MU0) - f(BETA0 - hb, MU0)) / (2 * hb)
    for hm in (1e-4, 5e-5):
        fd[("mu", hm)] = (f(BETA0, MU0 * (1 + hm)) - f(BETA0, MU0 * (1 - hm))) / (2 * hm * MU0)
    print({"grad": grad, "fd": {f"{k[0]} h={k[1]}": v for k, v in fd.items()}})
    for (name, h), value in fd.items():
        assert abs(value) > 0.0
        assert grad[name] == pytest.approx(value, rel=1e-3), (name, h)
    # the differences themselves are converged in h (so the comparison means something)
    assert fd[("beta", 1e-5)] == pytest.approx(fd[("beta", 5e-6)], rel=1e-4)
    assert fd[("mu", 1e-4)] == pytest.approx(fd[("mu", 5e-5)], rel=1e-6)


@pytest.mark.parametrize("checkpoint", [pytest.param("step", marks=pytest.mark.slow), "sqrt"])
def test_checkpoint_policies_give_the_same_gradient(twin, checkpoint):
    ref_loss, ref, _, _ = _evaluate(twin, "none")
    obj = twin["objective"](checkpoint)
    if checkpoint == "sqrt":  # the last segment is padded with no-op steps
        ro = obj.rollout
        assert math.ceil(ro.n_steps / ro.segment_length) * ro.segment_length > ro.n_steps
    loss, grad, _, info = _evaluate(twin, checkpoint)
    print({checkpoint: {n: abs(grad[n] / ref[n] - 1) for n in grad},
           "loss": abs(loss / ref_loss - 1)})
    assert int(info.code) == 0
    assert loss == pytest.approx(ref_loss, rel=1e-10)
    for name in ("beta", "mu"):
        assert grad[name] == pytest.approx(ref[name], rel=1e-10), name


def test_twin_experiment(twin):
    """β = 0.94 and μ = 0.1 Pa·s from β = 0.86 and μ = 1 Pa·s (ten times off).

    Why μ = 0.1 Pa·s (measured, benchmarks/results/identifiability.json): at water's 1e-3
    Pa·s a 10 % change of μ moves the levels of this collapse by 0.26 µm RMS (β + 0.005: 15
    µm); the noise-free twin is still recovered there, but no measurement could tell. At 0.1
    Pa·s the same 10 % moves them by 26 µm. Levenberg-Marquardt on forward-mode Jacobians
    (9-11 rollouts from either side); the default Adam loop (lr 0.1) is not within the
    tolerance after 60 iterations (from μ = 1: β + 0.0026, μ + 18 %; from μ = 0.01:
    β + 0.0076, μ − 7 %).
    """
    obj = twin["objective"]("none")
    res = obj.calibrate("gauss-newton", steps=12, progress=False)
    print(res.values, res.evaluations, res.misfit_before, res.misfit_after)
    assert abs(res.values["beta"] - BETA_TRUE) < 0.005
    assert abs(res.values["mu"] / MU_TRUE - 1.0) < 0.10
    assert res.misfit_after < 0.01 * res.misfit_before


def test_adam_loop_reports_history(twin):
    obj = twin["objective"]("none")
    seen = []
    res = obj.calibrate(steps=2, progress=lambda it, loss, v, g: seen.append(it))
    assert seen == [0, 1, 2]
    assert res.loss_history.shape == (3,) and res.value_history["beta"].shape == (3,)
    assert res.value_history["beta"][0] == pytest.approx(BETA0)
    assert res.grad_history["mu"][0] == pytest.approx(_evaluate(twin, "none")[1]["mu"],
                                                      rel=1e-10)
    assert res.loss_history[-1] < res.loss_history[0]  # Adam moved downhill
    # Adam's first step is -lr g / (|g| + eps) in the unconstrained θ (optax defaults, lr 0.1):
    # the recorded gradient has the sign and the transform that the loop applied
    for name in ("beta", "mu"):
        v = res.value_history[name]
        th = [float(obj.theta({name: v[k]})[name]) for k in (0, 1)]
        g = res.grad_history[name][0] * float(jax.grad(obj.transforms[name].forward)(th[0]))
        assert th[1] - th[0] == pytest.approx(-0.1 * g / (abs(g) + 1e-8), rel=1e-6), name
    # the reported values are the best iterate's; μ moved toward the truth (1 -> 0.82, while
    # β first moves away, 0.86 -> 0.844: μ's misfit dominates at the start)
    best = int(np.argmin(res.loss_history))
    assert res.misfit_after == pytest.approx(math.sqrt(res.loss_history[best]), rel=1e-12)
    for name in ("beta", "mu"):
        assert res.values[name] == res.value_history[name][best], name
    assert abs(res.values["mu"] - MU_TRUE) < 0.9 * abs(MU0 - MU_TRUE)


# -- the tutorial notebook --------------------------------------------------------------------

# executes the whole calibration notebook (about 1 min)
# -- slow ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_hard_rule_gradient_is_zero():
    """With the hard rule (11) d(loss)/dβ is exactly zero (while d/dμ is not)."""
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A, free_surface="hard")
    x = np.arange(0.5 * DR, 4 * A, 2 * DR)
    ro = C.Rollout(scene, np.full(len(x), 0.05), x, dt_max=5.5e-4)
    y = jnp.asarray(np.asarray(ro.run(scene.params)[0]) * 0.9)

    def loss(beta, mu):
        lv, _ = ro.levels(scene.params.replace(beta=beta, mu=mu))
        return jnp.mean((lv - y) ** 2)

    gb, gm = jax.jit(jax.grad(loss, argnums=(0, 1)))(scene.params.beta, scene.params.mu)
    assert float(gb) == 0.0 and float(gm) != 0.0


@pytest.mark.slow
def test_spheric_test5_calibration(tmp_path):
    """Fit β, μ on snapshots 1-4 of SPHERIC Test 5; the held-out snapshots 5-8 must not get
    worse (about half an hour on the 2-core CPU machine)."""
    root = pathlib.Path(__file__).resolve().parent.parent
    subprocess.run([sys.executable, "-m", "benchmarks.calibrate_spheric", "--out",
                    str(tmp_path)], cwd=root, check=True, capture_output=True)
    s = json.loads((tmp_path / "calibrate_spheric.json").read_text())
    assert s["misfit_fit_m"]["after"] < s["misfit_fit_m"]["before"]
    assert s["misfit_held_out_m"]["after"] <= s["misfit_held_out_m"]["before"]


def test_rollouts_read_levels_above_the_scenes_own_bed():
    """A calibration's levels are above the datum like its data (`case_data_points` adds the
    bed to "depth" data): a rollout's gauge carries its scene's bed by default
    (`_rollout.scene_bed`: `_scenes.bed_elevation` traced), on the bump and off it; None on a
    flat bed; ``bed=None`` reads depths. Before it, `jisph calibrate cadam_bump` compared
    depths with levels at the crest gauge (computed 0.19 m against measured 0.52 m)."""
    from jisph._rollout import gauge_for, scene_bed
    from jisph._scenes import bed_elevation, bed_polyline

    case = jisph.load_case("cadam_bump", **{"resolution.dr": 0.1})
    scene = case.build()
    x = np.array([19.5, 25.5, 27.0, 28.5, 30.0, 35.5])
    want = bed_elevation(bed_polyline(case), x)
    assert want[3] == pytest.approx(0.4) and want[0] == 0.0 and 0.1 < want[2] < 0.3
    got = np.asarray(jax.jit(scene_bed(scene))(jnp.asarray(x)))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    gauge, flat = gauge_for(scene), gauge_for(scene, bed=None)
    px = jnp.asarray(x)  # one particle under each station
    level, depth = (g.level(px, px, jnp.ones_like(px)) for g in (gauge, flat))
    np.testing.assert_allclose(np.asarray(level - depth), want, rtol=0, atol=1e-15)
    assert float(jnp.min(depth)) > 0
    assert scene_bed(jisph.load_case("spheric_test5", **{"resolution.dr": 0.02}).build()) is None
    assert scene_bed(jisph.column_collapse(a=0.05, dr=0.01)) is None
    with pytest.raises(ValueError, match="bed = 'datum'"):
        gauge_for(scene, bed="datum")
