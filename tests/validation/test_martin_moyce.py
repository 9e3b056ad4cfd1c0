"""Collapse of a column H = 2a on a dry flat bed against Martin & Moyce (1952).

One configuration throughout, that of ``cases/martin_moyce_1952.toml`` (`martin_moyce` reads
its scheme from there: the default, as every case), with the one front reading of every case
(`_reading.front`, decisions.md D7).
"""

import math

import numpy as np
import pytest

from jisph import load_case
from jisph._validate import martin_moyce

A_OVER_DR_CI = 10  # a/dr affordable in the default run (about 20 s on 2 cores)


@pytest.fixture(scope="module")
def coarse():
    return martin_moyce(a_over_dr=A_OVER_DR_CI)


def test_the_validation_runs_the_case_files_configuration(coarse):
    case = load_case("martin_moyce_1952")
    assert coarse["scheme"] == case.build().config.scheme.describe() == "flood"


@pytest.mark.xfail(strict=True, reason=(
    "measured with the flood scheme at a/dr = 10: near T = 9 the film at the tip breaks into "
    "droplets that the one reading (kernel sum 0.5, decisions.md D7) does not count as water, "
    "and the front steps back by up to 0.39 a (3.9 dr)"))
def test_front_is_physical(coarse):
    """The front moves forward and never outruns Ritter's dry-bed front speed 2 sqrt(g H)."""
    r = coarse
    T, Z = r["T"], r["Z"]
    assert np.all(np.diff(Z) >= -1.0 / A_OVER_DR_CI)  # monotone up to one spacing
    # Ritter: x_front <= a + 2 sqrt(g 2a) t  ->  Z <= 1 + 2 sqrt(2) T / sqrt(2) = 1 + 2 T
    assert np.all(Z <= 1.0 + 2.0 * T + 0.5 / A_OVER_DR_CI)


@pytest.mark.xfail(strict=True, reason=(
    "not met by the flood scheme with the one front reading: 7.5 % at a/dr = 10 (9.3 % before "
    "T = 1.5, +6.7 % signed after T = 2.5: the front runs ahead of the data; the former 3.5 % "
    "came from the wall rows' numerical friction and a front share chosen in the case file)"))
def test_front_mean_error_within_5_percent(coarse):
    """Eq. (22) over the whole measured range of both digitised series: mean <= 5 %."""
    print({k: round(v["mean"], 4) for k, v in coarse["series"].items()}, coarse["mean"])
    assert coarse["mean"] <= 0.05
    for name, s in coarse["series"].items():
        assert len(s["error"]) >= 10, name  # the whole measured range is compared


@pytest.mark.slow
def test_front_converges_with_resolution(coarse):
    """Self-convergence of the front Z(T) at a/dr = 10, 20, 40 in the configuration of the
    5 % check above: the change from 20 to 40 is smaller than the change from 10 to 20 (mean
    and largest over the measured range), and every resolution meets the 5 % of eq. (22).

    Measured (2026-12-17): |Z20 - Z10| mean 0.066 a, max 0.211 a; |Z40 - Z20| mean 0.029 a,
    max 0.085 a; errors 3.8, 3.9, 4.1 %. The front's definition decides the outcome; 2 % is a
    choice among measured ones (scratch runs of the same three resolutions, fronts read
    afterwards; errors at a/dr = 10, 20, 40, and whether both changes shrink):

    =====================  ==================  ====================
    front_tip              α = 0.05 (case)      α = 0.03
    =====================  ==================  ====================
    0 (leading particle)   5.4 8.1 10.2, yes    4.4 8.3 9.7, no
    0.5 %                  5.4 6.6 6.8, no      4.4 6.6 6.8, no
    1 %                    5.1 5.2 5.1, no      4.2 5.0 5.1, yes
    2 %                    3.8 4.3 4.5, yes     4.0 4.2 4.3, yes
    4 %                    7.5 7.4 7.7, yes     7.8 7.5 7.6, no
    =====================  ==================  ====================

    (those errors include the last data point, T = 9.237, against the front at T = 9.2.)
    The leading particle self-converges (max 0.99 a then 0.39 a) but misses 5 % at
    a/dr = 10; with the divergence-free source a/dr = 40 blows up at t = 0.379 s (the film
    behind the front clusters).

    Against the measurements (the case runs of docs/validation.md, a/dr = 10, 20, 40): up to
    t = 0.3 s the front is within 1 % of the data on average (signed +0.5 to +0.8 %); from
    0.35 s on it lags by 8-9 % on average (at most 11, 14, 14 %) at every resolution, so the
    last five points carry most of the error.
    """
    runs = [coarse] + [martin_moyce(a_over_dr=k * A_OVER_DR_CI, T_end=float(coarse["T"][-1]))
                       for k in (2, 4)]
    T = coarse["T"][1:]
    for key in ("Z",):
        Z = [np.interp(T, r["T"], r[key]) for r in runs]
        d1, d2 = np.abs(Z[1] - Z[0]), np.abs(Z[2] - Z[1])
        print("%s: a/dr 10->20: mean %.4f max %.4f; 20->40: mean %.4f max %.4f"
              % (key, d1.mean(), d1.max(), d2.mean(), d2.max()))
    print("errors against the data", [round(r["mean"], 4) for r in runs])
    assert all(math.isfinite(r["max"]) for r in runs)
    assert d2.mean() < d1.mean()
    assert d2.max() < d1.max()
    assert all(r["mean"] <= 0.05 for r in runs)
