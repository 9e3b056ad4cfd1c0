"""Collapse of a column H = 2a on a dry flat bed against Martin & Moyce (1952)."""

import math

import numpy as np
import pytest

from jisph import SimulationError
from jisph._validate import martin_moyce

A_OVER_DR_CI = 10  # a/dr affordable in the default run (about 20 s on 2 cores)


@pytest.fixture(scope="module")
def coarse():
    return martin_moyce(a_over_dr=A_OVER_DR_CI)


def test_front_is_physical(coarse):
    """The front moves forward and never outruns Ritter's dry-bed front speed 2 sqrt(g H)."""
    r = coarse
    T, Z = r["T"], r["Z"]
    assert np.all(np.diff(Z) >= -1.0 / A_OVER_DR_CI)  # monotone up to one spacing
    # Ritter: x_front <= a + 2 sqrt(g 2a) t  ->  Z <= 1 + 2 sqrt(2) T / sqrt(2) = 1 + 2 T
    assert np.all(Z <= 1.0 + 2.0 * T + 0.5 / A_OVER_DR_CI)


def test_front_mean_error_within_5_percent(coarse):
    """Eq. (22) over the whole measured range of both digitised series: mean <= 5 %
    (measured 4.2 % at a/dr = 10: 5.3 % on the 1.125 in series, 3.5 % on the 2.25 in one)."""
    assert coarse["mean"] <= 0.05
    for name, s in coarse["series"].items():
        assert len(s["error"]) >= 10, name  # the whole measured range is compared


@pytest.mark.slow
@pytest.mark.xfail(strict=True, raises=SimulationError, reason="measured: the a/dr = 40 run "
                   "blows up at t = 0.379 s (β = 0.96, two-level CG; 0.357 s with Jacobi, "
                   "0.289 s at β = 0.94); advanced in outputs every 0.005 s instead of every "
                   "T = 0.1 it passes t = 0.45 s: the blow-up depends on the step sequence. "
                   "With β = 0.98 it runs "
                   "and the mean change halves (|Z20 - Z10| 0.50 a, |Z40 - Z20| 0.25 a) but the "
                   "largest does not (1.32 a, 1.44 a). At 0.94, with negative pressures clamped "
                   "it runs, but does not converge either: |Z20 - Z10| mean 0.171 a, max 0.28 a; "
                   "|Z40 - Z20| mean 0.172 a, max 0.45 a (the leading particle runs ahead more "
                   "at every refinement; issue-2 closing note)")
def test_front_converges_with_resolution(coarse):
    """Self-convergence of the front Z(T) at a/dr = 10, 20, 40: the change from 20 to 40 is
    smaller than the change from 10 to 20 (mean and largest over the measured range).

    Not convergence towards the measurements: the finer fronts lead the data more (the error of
    eq. 22 grows from 4 % at a/dr = 10 to 7 % at 20, docs/validation.md): the resolved
    inviscid front runs ahead of the laboratory one, which lags through the gate's opening and
    the bed's friction, neither of which is modelled. That comparison is reported, not asserted.
    """
    runs = [coarse] + [martin_moyce(a_over_dr=k * A_OVER_DR_CI, T_end=float(coarse["T"][-1]))
                       for k in (2, 4)]
    T = coarse["T"][1:]
    Z = [np.interp(T, r["T"], r["Z"]) for r in runs]
    d1, d2 = np.abs(Z[1] - Z[0]), np.abs(Z[2] - Z[1])
    print("a/dr 10->20: mean %.4f max %.4f; 20->40: mean %.4f max %.4f; data error %s"
          % (d1.mean(), d1.max(), d2.mean(), d2.max(), [round(r["mean"], 4) for r in runs]))
    assert all(math.isfinite(r["max"]) for r in runs)
    assert d2.mean() < d1.mean()
    assert d2.max() < d1.max()


@pytest.mark.slow
def test_front_converges_with_resolution_with_the_compression_source():
    """The same self-convergence check with source="compression" (the density term of the
    mixed source on compressed particles only), which keeps the a/dr = 40 run from the
    particle clustering in the thin film that blows up the divergence-free one. Measured:
    |Z20 - Z10| mean 0.351 a, max 0.989 a; |Z40 - Z20| mean 0.081 a, max 0.289 a; errors
    against the data 5.4, 8.3, 10.2 % (the finer fronts lead the data more, as above)."""
    runs = [martin_moyce(a_over_dr=A_OVER_DR_CI, source="compression")]
    runs += [martin_moyce(a_over_dr=k * A_OVER_DR_CI, T_end=float(runs[0]["T"][-1]),
                          source="compression") for k in (2, 4)]
    T = runs[0]["T"][1:]
    Z = [np.interp(T, r["T"], r["Z"]) for r in runs]
    d1, d2 = np.abs(Z[1] - Z[0]), np.abs(Z[2] - Z[1])
    print("a/dr 10->20: mean %.4f max %.4f; 20->40: mean %.4f max %.4f; data error %s"
          % (d1.mean(), d1.max(), d2.mean(), d2.max(), [round(r["mean"], 4) for r in runs]))
    assert d2.mean() < 0.5 * d1.mean()
    assert d2.max() < d1.max()
