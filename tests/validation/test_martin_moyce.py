"""Collapse of a column H = 2a on a dry flat bed against Martin & Moyce (1952)."""

import math

import numpy as np
import pytest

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
@pytest.mark.xfail(strict=True, reason="measured: mean error 4.2 % at a/dr = 10 but 8.0 % at "
                   "a/dr = 20 - the finer front leads the data more; no convergence towards "
                   "the measurements (see the issue-2 closing note)")
def test_front_converges_with_resolution(coarse):
    fine = martin_moyce(a_over_dr=2 * A_OVER_DR_CI)
    assert fine["mean"] <= coarse["mean"] + 1e-3
    assert math.isfinite(fine["max"])
