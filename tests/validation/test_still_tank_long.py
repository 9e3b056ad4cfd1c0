"""The still tank at twice the acceptance resolution: 1 m x 0.5 m, dr = 0.01 m, 3 s (slow:
~5 min). The dr = 0.02 acceptance run is in the default suite (tests/test_step.py)."""

import math

import numpy as np
import pytest

import jisph
from jisph import Simulation

RHO, G, H, DR = 1000.0, 9.81, 0.5, 0.01


@pytest.fixture(scope="module")
def long_run():
    scene = jisph.still_tank(length=1.0, depth=H, dr=DR)
    sim = Simulation.from_scene(scene, chunk_steps=256)
    state = sim.advance(3.0)
    return scene, sim, state


def _bed_pressure(scene, state):
    x, p, k = (np.asarray(a) for a in (state.position, state.pressure, state.kind))
    dr = scene.config.dr
    mid = (x[:, 0] > 0.2) & (x[:, 0] < 0.8)
    wall = mid & (k == 1) & (np.abs(x[:, 1] + dr / 2) < 1e-9)
    row1 = mid & (k == 0) & (x[:, 1] < dr)
    return 0.5 * (p[wall].mean() + p[row1].mean())


@pytest.mark.slow
def test_bed_pressure_and_containment(long_run):
    scene, sim, state = long_run
    assert abs(_bed_pressure(scene, state) / (RHO * G * H) - 1) < 0.02
    x = np.asarray(state.position)[np.asarray(state.kind) == 0]
    assert x[:, 1].min() > 0 and x[:, 0].min() > 0 and x[:, 0].max() < 1.0
    assert sim.cg_failures == 0


@pytest.mark.slow
def test_still_after_three_seconds(long_run):
    """Measured: v_max 4.6e-5 sqrt(gH) at 3 s, 1.8e-4 at most at the half-second samples."""
    _, sim, state = long_run
    speed = np.linalg.norm(np.asarray(state.velocity), axis=1)[np.asarray(state.kind) == 0]
    assert speed.max() < 1e-3 * math.sqrt(G * H)
    assert max(sim.history["v_max"]) < 1e-3 * math.sqrt(G * H)
