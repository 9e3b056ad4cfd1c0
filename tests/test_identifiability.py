"""The identifiability report and the fit / held-out split of `jisph calibrate` (issue 31):
`identifiability` on linear models whose JᵀJ is known by hand, the --holdout SPEC parser
and mask (good and bad input), and one small CLI run (SPHERIC Test 5 at dr = 0.019 m to
the first snapshot, the size of tests/test_cli.py) that writes both blocks."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from jisph._calibrate import (HOLDOUT_FORMS, holdout_mask, identifiability, misfit_summary,
                              parse_holdout)

ENV = dict(os.environ, JAX_PLATFORMS="cpu")
TIGHT = 1e-12


def _parallel(u, v):
    """|cos| of the angle between two vectors: eigenvectors are defined up to sign."""
    return abs(float(np.dot(u, v))) / (np.linalg.norm(u) * np.linalg.norm(v))


# -- identifiability on hand-made linear models -------------------------------------------------

def test_eigen_decomposition_and_correlation_of_a_known_normal_matrix():
    """J = [[1, 1], [1, 0], [0, 1]]: JᵀJ = [[2, 1], [1, 2]], eigenvalues 3 and 1 along
    (1, 1)/√2 and (1, −1)/√2, (JᵀJ)⁻¹ = [[2, −1], [−1, 2]]/3: correlation −1/2; with
    r = (0.1, −0.2, 0.1), σ² = 0.06/(3 − 2) and se = √(0.06 · 2/3) = 0.2."""
    jac = np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    r = np.array([0.1, -0.2, 0.1])
    rep = identifiability(jac, r, ["a", "b"])
    np.testing.assert_allclose(rep["eigenvalues"], [3.0, 1.0], rtol=TIGHT)
    assert _parallel(rep["eigenvectors"][0], [1.0, 1.0]) == pytest.approx(1.0, abs=TIGHT)
    assert _parallel(rep["eigenvectors"][1], [1.0, -1.0]) == pytest.approx(1.0, abs=TIGHT)
    assert rep["condition_number"] == pytest.approx(3.0, rel=TIGHT)
    assert rep["rank"] == 2 and not rep["rank_deficient"]
    np.testing.assert_allclose(rep["correlation"], [[1.0, -0.5], [-0.5, 1.0]], atol=TIGHT)
    assert rep["sigma"] == pytest.approx(math.sqrt(0.06), rel=TIGHT)
    np.testing.assert_allclose(rep["standard_errors"], [0.2, 0.2], rtol=TIGHT)
    # σ/√λ along each direction
    np.testing.assert_allclose(rep["direction_errors"],
                               [math.sqrt(0.06 / 3), math.sqrt(0.06)], rtol=TIGHT)
    # a common scale of J and r (the weighting) leaves the covariance as it is
    scaled = identifiability(7.0 * jac, 7.0 * r)
    np.testing.assert_allclose(scaled["eigenvalues"], [147.0, 49.0], rtol=TIGHT)
    np.testing.assert_allclose(scaled["standard_errors"], rep["standard_errors"], rtol=1e-10)
    np.testing.assert_allclose(scaled["correlation"], rep["correlation"], atol=1e-12)


def test_orthogonal_parameters_are_uncorrelated():
    jac = np.array([[3.0, 0.0], [0.0, 0.5], [0.0, 0.0], [0.0, 0.0]])
    rep = identifiability(jac, np.array([0.0, 0.0, 1.0, 1.0]))
    np.testing.assert_allclose(rep["eigenvalues"], [9.0, 0.25], rtol=TIGHT)
    np.testing.assert_allclose(np.abs(rep["eigenvectors"]), np.eye(2), atol=TIGHT)
    assert rep["condition_number"] == pytest.approx(36.0, rel=TIGHT)
    np.testing.assert_allclose(rep["correlation"], np.eye(2), atol=TIGHT)
    # σ² = 2/(4 − 2) = 1: se = 1/3 and 2
    np.testing.assert_allclose(rep["standard_errors"], [1.0 / 3.0, 2.0], rtol=TIGHT)


@pytest.mark.parametrize("c", [2.0, -3.0])
def test_collinear_parameters_are_flagged(c):
    """J = [a, c a]: only a + c b is seen. Rank 1 is flagged, the unseen combination is
    (c, −1)/√(1 + c²), the condition number and both standard errors are infinite and the
    correlation is sign(c)."""
    a = np.linspace(0.0, 1.0, 5)
    rep = identifiability(np.stack([a, c * a], axis=1), np.linspace(-1.0, 1.0, 5))
    assert rep["rank"] == 1 and rep["rank_deficient"]
    assert rep["eigenvalues"][0] == pytest.approx((1 + c * c) * float(a @ a), rel=TIGHT)
    assert rep["eigenvalues"][1] <= 1e-12 * rep["eigenvalues"][0]
    assert _parallel(rep["eigenvectors"][0], [1.0, c]) == pytest.approx(1.0, abs=TIGHT)
    assert _parallel(rep["eigenvectors"][1], [c, -1.0]) == pytest.approx(1.0, abs=TIGHT)
    assert math.isinf(rep["condition_number"])
    assert np.all(np.isinf(rep["standard_errors"]))
    assert math.isfinite(rep["direction_errors"][0]) and math.isinf(rep["direction_errors"][1])
    assert rep["correlation"][0, 1] == pytest.approx(math.copysign(1.0, c), abs=1e-12)


def test_a_parameter_without_effect():
    """A zero column: rank deficient, that parameter's standard error is infinite and its
    correlations undefined (nan); the other parameter's are as if it were alone."""
    x = np.array([1.0, 2.0, 3.0])
    r = np.array([0.1, -0.1, 0.2])
    rep = identifiability(np.stack([x, np.zeros(3)], axis=1), r)
    assert rep["rank"] == 1 and rep["rank_deficient"]
    assert math.isinf(rep["standard_errors"][1]) and math.isnan(rep["correlation"][0, 1])
    assert rep["standard_errors"][0] == pytest.approx(
        math.sqrt(float(r @ r) / 2 / float(x @ x)), rel=TIGHT)


def test_standard_errors_of_a_linear_regression_match_the_textbook_formula():
    """y = a + b x + noise, fitted by least squares: se(b) = σ/√Sxx, se(a) =
    σ √(1/n + x̄²/Sxx), corr(a, b) = −x̄/√(Σx²/n), σ² = RSS/(n − 2)."""
    rng = np.random.default_rng(31)
    x = np.linspace(0.0, 2.0, 25)
    y = 0.3 + 1.7 * x + 0.05 * rng.standard_normal(x.size)
    jac = np.stack([np.ones_like(x), x], axis=1)
    p, *_ = np.linalg.lstsq(jac, y, rcond=None)
    r = jac @ p - y
    n, xm = x.size, x.mean()
    sxx = float(np.sum((x - xm) ** 2))
    sigma = math.sqrt(float(r @ r) / (n - 2))
    rep = identifiability(jac, r, ["a", "b"])
    assert rep["sigma"] == pytest.approx(sigma, rel=1e-12)
    assert rep["standard_errors"][1] == pytest.approx(sigma / math.sqrt(sxx), rel=1e-10)
    assert rep["standard_errors"][0] == pytest.approx(
        sigma * math.sqrt(1 / n + xm**2 / sxx), rel=1e-10)
    assert rep["correlation"][0, 1] == pytest.approx(
        -xm / math.sqrt(float(np.mean(x * x))), rel=1e-10)


def test_fewer_points_than_parameters():
    rep = identifiability(np.array([[1.0, 2.0]]), np.array([0.5]))
    assert rep["rank"] == 1 and rep["rank_deficient"] and len(rep["eigenvalues"]) == 2
    assert math.isnan(rep["sigma"]) and np.all(np.isinf(rep["standard_errors"]))


def test_identifiability_refuses_bad_input():
    with pytest.raises(ValueError, match="M = 3 residuals"):
        identifiability(np.ones((2, 2)), np.ones(3))
    with pytest.raises(ValueError, match="not finite"):
        identifiability(np.array([[1.0], [math.nan]]), np.ones(2))
    with pytest.raises(ValueError, match="1 names for 2"):
        identifiability(np.ones((3, 2)), np.ones(3), ["a"])


# -- the --holdout SPEC ---------------------------------------------------------------------------

@pytest.mark.parametrize("spec, parsed", [
    ("t=0.3,0.5", ("t", "=", (0.3, 0.5))),
    (" t = 0.3 ", ("t", "=", (0.3,))),
    ("t>1.2", ("t", ">", (1.2,))),
    ("t<0.4", ("t", "<", (0.4,))),
    ("x=1.5,2.0", ("x", "=", (1.5, 2.0))),
    ("x>-0.5", ("x", ">", (-0.5,))),
])
def test_holdout_spec_parses(spec, parsed):
    assert parse_holdout(spec) == parsed


@pytest.mark.parametrize("spec, problem", [
    ("", "no '=', '>' or '<'"),
    ("t 0.3", "no '=', '>' or '<'"),
    ("z=1", "'z' is not t or x"),
    ("=1", "'' is not t or x"),
    ("t=", "'' is not a (finite) number"),
    ("t=0.3,abc", "'abc' is not a (finite) number"),
    ("t>1,2", "'1,2' is not a (finite) number"),
    ("t>=1", "'=1' is not a (finite) number"),
    ("t=nan", "'nan' is not a (finite) number"),
    ("x<inf", "'inf' is not a (finite) number"),
])
def test_bad_holdout_spec_names_the_problem_and_the_forms(spec, problem):
    with pytest.raises(ValueError) as e:
        parse_holdout(spec)
    assert problem in str(e.value) and f"--holdout {spec!r}" in str(e.value)
    assert all(form in str(e.value) for form in HOLDOUT_FORMS)


T = np.array([0.156, 0.156, 0.219, 0.219, 0.281])
X = np.array([0.4, 0.6, 0.4, 0.6, 0.8])


def test_holdout_mask_selects_times_windows_and_stations():
    assert holdout_mask([], T, X).tolist() == [False] * 5
    assert holdout_mask("t=0.219", T, X).tolist() == [False, False, True, True, False]
    assert holdout_mask(["t=0.156,0.281"], T, X).tolist() == [True, True, False, False, True]
    assert holdout_mask(["t>0.2"], T, X).tolist() == [False, False, True, True, True]
    assert holdout_mask(["t<0.2"], T, X).tolist() == [True, True, False, False, False]
    assert holdout_mask(["x=0.6"], T, X).tolist() == [False, True, False, True, False]
    assert holdout_mask(["x>0.7"], T, X).tolist() == [False, False, False, False, True]
    # several SPECs: their union
    assert holdout_mask(["x=0.6", "t=0.281"], T, X).tolist() == [False, True, False, True, True]


def test_holdout_mask_refuses_what_selects_nothing_or_everything():
    with pytest.raises(ValueError, match=r"no data point at t = 0\.3 s; the data's times: "
                                         r"0\.156, 0\.219, 0\.281 s"):
        holdout_mask(["t=0.219,0.3"], T, X)
    with pytest.raises(ValueError, match=r"no data point at x = 1\.5 m; the data's positions: "
                                         r"0\.4, 0\.6, 0\.8 m"):
        holdout_mask(["x=1.5"], T, X)
    with pytest.raises(ValueError, match=r"'t>0\.3' holds out no point; the data's times"):
        holdout_mask(["t>0.3"], T, X)
    with pytest.raises(ValueError, match="holds out all 5 points: nothing is left to fit"):
        holdout_mask(["t>0.1"], T, X)
    with pytest.raises(ValueError, match="holds out all 5 points"):
        holdout_mask(["t<0.2", "t>0.2"], T, X)
    many = np.linspace(0.0, 1.0, 50)
    with pytest.raises(ValueError, match="50 values from 0 to 1 s .use a window"):
        holdout_mask(["t=0.33"], many, many)


def test_misfit_summary_is_eq22_of_the_depth():
    """Eq. (22) divides by the measured depth: a level 0.5 m above a bed at 0.4 m measured as
    0.6 m is 100 % off, not 17 %."""
    m = misfit_summary([0.5, 0.1], [0.6, 0.1], bed=[0.4, 0.0])
    assert m["points"] == 2 and m["eq22_max"] == pytest.approx(0.5, rel=TIGHT)
    assert m["eq22_mean"] == pytest.approx(0.25, rel=TIGHT)
    assert m["rms_m"] == pytest.approx(math.sqrt(0.01 / 2), rel=TIGHT)
    assert misfit_summary([], [])["points"] == 0


# -- the CLI ---------------------------------------------------------------------------------------

def jisph(*args):
    return subprocess.run([sys.executable, "-m", "jisph", *args], capture_output=True,
                          text=True, env=ENV, timeout=600)


SMALL = ("spheric_test5", "--dr", "0.025", "--t-end", "0.16", "--quiet")


def test_calibrate_refuses_a_holdout_time_not_in_the_data(tmp_path):
    out = tmp_path / "o"
    r = jisph("calibrate", *SMALL, "--holdout", "t=0.3", "--out", str(out))
    assert r.returncode == 2, r.stderr
    assert "no data point at t = 0.3 s; the data's times: 0.156 s" in r.stderr
    assert not out.exists()


def test_calibrate_reports_identifiability_and_the_held_out_points(tmp_path):
    """One Gauss-Newton step with the points past x = 0.8 m held out: calibration.json has
    both blocks with finite numbers, the loss history counts the fitted points only (its
    start is the mean square over the rows marked 0 in calibration.csv, not over all), and
    the split's figures are those of the written levels."""
    from jisph._output import read_table

    out = tmp_path / "cal"
    r = jisph("calibrate", *SMALL, "--steps", "1", "--holdout", "x>0.8", "--out", str(out))
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "calibration.json").read_text())
    cols, _, _ = read_table(out / "calibration.csv")
    held = cols["holdout"].astype(bool)
    assert held.tolist() == (cols["x_m"] > 0.8).tolist() and 0 < held.sum() < len(held)
    assert s["fit_points"] == int((~held).sum()) and s["points"] == len(held)

    def mse(name, sel):
        return float(np.mean((cols[name][sel] - cols["measured_m"][sel]) ** 2))

    assert s["loss_history_m2"][0] == pytest.approx(mse("before_m", ~held), rel=1e-9)
    assert abs(s["loss_history_m2"][0] - mse("before_m", slice(None))) > 1e-3 * mse(
        "before_m", slice(None))
    best = int(np.argmin(s["loss_history_m2"]))
    assert s["loss_history_m2"][best] == pytest.approx(mse("after_m", ~held), rel=1e-9)

    h = s["holdout"]
    assert h["spec"] == ["x>0.8"]
    for key, sel in (("fit", ~held), ("held_out", held)):
        block = h[key]
        assert block["points"] == int(sel.sum())
        assert all(isinstance(v, float) and math.isfinite(v) for k, v in block.items()
                   if k != "points"), block
        assert block["rms_before_m"] == pytest.approx(math.sqrt(mse("before_m", sel)), rel=1e-9)
        err = np.abs(cols["after_m"][sel] / cols["measured_m"][sel] - 1)  # a flat bed
        assert block["eq22_mean_after"] == pytest.approx(float(err.mean()), rel=1e-9)

    ident = s["identifiability"]
    for key in ("start", "calibrated"):
        rep = ident[key]
        assert set(rep["standard_errors"]) == {"beta", "mu"}
        for coords in ("theta", "relative"):
            c = rep[coords]
            assert c["points"] == s["fit_points"] and c["names"] == ["beta", "mu"]
            flat = [c["condition_number"], c["sigma"], *c["eigenvalues"],
                    *np.ravel(c["eigenvectors"]), *np.ravel(c["correlation"])]
            assert all(isinstance(v, float) and math.isfinite(v) for v in flat), (key, coords)
            assert c["eigenvalues"][0] >= c["eigenvalues"][1] > 0
            # σ is the dof-corrected RMS of the fitted misfit at those values
            lv = "before_m" if key == "start" else "after_m"
            n = s["fit_points"]
            assert c["sigma"] == pytest.approx(math.sqrt(mse(lv, ~held) * n / (n - 2)),
                                               rel=1e-6)
    assert "identifiability at the calibrated values" in r.stdout
    assert "held out" in r.stdout and "eq. (22)" in r.stdout
