"""The short stress set (issue 5); the full suite is `python -m benchmarks.stress`
(benchmarks/results/stress.json). Each run: no NaN/Inf, no fluid across a wall, the mass exact
(fluid particle count), kinetic energy bounded; a run pushed too far stops loudly with its
last good state."""

import pathlib
import subprocess
import sys

import numpy as np
import pytest

from jisph import _stress as stress


@pytest.fixture(scope="module")
def still():
    return stress.still_tank(t_end=1.0, laplacian="brookshaw")


@pytest.fixture(scope="module")
def jitter():
    return stress.still_tank(t_end=1.0, jitter=0.2, laplacian="brookshaw")


def _sound(r):
    assert r["stopped"] is None, r["stopped"]
    assert r["finite"]
    assert r["crossed_wall"] == 0
    assert r["n_fluid"] == r["n_fluid_start"]  # mass = n rho0 dr^2, exact
    assert r["cg_failures"] == 0


def test_still_tank_energy_stays_small(still):
    """1 s of still water: kinetic energy below 1e-4 M g H (measured 3.9e-5 at 1 s, and
    growing). Over 20 s (benchmarks/results/stress.json) it does not blow up but bursts to
    5.1e-3 M g H (v_max 0.26 sqrt(g H)) at about 6 s: still water is not still (issue 2)."""
    _sound(still)
    assert still["ke_max_over_MgH"] < 1e-4


def test_jittered_still_tank_relaxes(jitter):
    """Positions jittered by up to 0.2 dr: over the first second the released energy
    (measured peak 6.2e-4 M g H at 0.1 s) decays (1.8e-4 at 1 s). Not beyond: over 5 s
    (benchmarks/results/stress.json) it grows again to 1.0e-3 with the surface-corner swirls
    of the unjittered tank."""
    _sound(jitter)
    ke = np.asarray(jitter["ke_over_MgH"])
    assert ke.max() < 1e-3
    assert ke[-1] < 0.5 * ke.max()


def test_float32_follows_float64():
    """The collapse to 0.1 s in float32 and float64: fronts within 1e-5 a. Measured 2.8e-7 a
    (3.4e-7 in benchmarks/results/stress_quick.json), a few float32 roundings of the front at
    2.38 a (eps 1.2e-7); the bound leaves 30x for other CPUs and XLA versions. The runs part
    later (3.6e-3 a at 0.3 s, benchmarks/results/stress.json), so the bound holds for 0.1 s."""
    r = stress.dtype_compare(t_end=0.1)
    for k in ("float32", "float64"):
        _sound(r[k])
    assert r["front_difference_over_a"] < 1e-5


def test_too_large_a_step_is_rejected_and_the_run_goes_on():
    """CFL 0.3 lets the front move more than the neighbour guard (0.25 dr) in one step: those
    steps are rejected and retried with half the Δt (counted), and the run reaches its end
    with a finite state and nothing through a wall (decisions.md D6)."""
    r = stress.collapse(t_end=0.1, cfl=0.3)
    assert r["stopped"] is None and r["rejected"] > 0
    assert r["last_good_state_finite"] and r["crossed_wall"] == 0


def test_one_command_runs_the_parts_asked_for():
    """`python -m benchmarks` runs the named parts in order and nothing else."""
    root = pathlib.Path(__file__).resolve().parent.parent
    parts = subprocess.run([sys.executable, "-c", "from benchmarks.__main__ import PARTS; "
                            "print(' '.join(PARTS))"], cwd=root, capture_output=True,
                           text=True, check=True).stdout.split()
    r = subprocess.run([sys.executable, "-m", "benchmarks", "--skip", *parts], cwd=root,
                       capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "", r.stderr
    r = subprocess.run([sys.executable, "-m", "benchmarks", "--only"], cwd=root,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "needs at least one of: pareto" in r.stderr
