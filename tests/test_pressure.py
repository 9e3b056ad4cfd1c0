"""PPE operator: symmetric positive definite on a real wall + free-surface configuration; the
CG meets its tolerance and agrees with an independent dense solve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import _pressure


def _capture(laplacian):
    """Run a small dam break a few steps, then capture the PPE of the next step."""
    scene = jisph.column_collapse(a=0.05, dr=0.005, tank_length=0.2, laplacian=laplacian)
    sim = scene.simulation(chunk_steps=16)
    sim.advance(0.02)  # motion, a free surface and wetted walls
    seen = {}

    def recording(system, b, x0):
        seen.update(system=system, b=b, x0=x0)
        return jisph.dense_solve(system, b)

    step = jisph.make_step(scene.config, scene.spec, sim.pair_capacity, solve=recording)
    step((sim.state, sim.nbrs, jnp.asarray(0, jnp.int32)), sim.params, jnp.asarray(1.0))
    return scene, sim, seen


@pytest.fixture(scope="module", params=["projection", "brookshaw"])
def captured(request):
    return _capture(request.param)


def test_operator_symmetric(captured):
    _, _, seen = captured
    a = seen["system"]
    rng = np.random.default_rng(0)
    n = a.s.shape[0]
    for _ in range(3):
        x, y = (jnp.asarray(rng.normal(size=n)) for _ in range(2))
        xay = float(jnp.dot(x, a.matvec(y)))
        yax = float(jnp.dot(y, a.matvec(x)))
        assert abs(xay - yax) <= 1e-12 * max(abs(xay), 1.0)


def test_operator_positive_definite(captured):
    _, _, seen = captured
    dense = np.asarray(_pressure.dense_matrix(seen["system"]))
    np.testing.assert_allclose(dense, dense.T, rtol=0, atol=1e-12 * np.abs(dense).max())
    ev = np.linalg.eigvalsh(0.5 * (dense + dense.T))
    s = np.asarray(seen["system"].s)
    assert (s > 0).sum() > 50  # a real interior, not only Dirichlet rows
    assert ev.min() > 0, f"smallest eigenvalue {ev.min():.3e}"
    # Lanczos-free bound: condition number stays finite and recorded
    assert np.isfinite(ev.max() / ev.min())


def test_cg_meets_tolerance_and_matches_dense(captured):
    scene, _, seen = captured
    system, b = seen["system"], seen["b"]
    solve = _pressure.make_cg_solve(rtol=1e-10, maxiter=5000)
    x, info = jax.jit(solve)(system, b, seen["x0"])
    assert bool(info.converged)
    assert float(info.residual) <= 1e-10 * 1.0001
    # independent check of the solved system with a dense LU solve
    x_ref = np.linalg.solve(np.asarray(_pressure.dense_matrix(system)), np.asarray(b))
    np.testing.assert_allclose(np.asarray(x), x_ref, rtol=0,
                               atol=1e-7 * np.abs(x_ref).max())
    # the residual is recomputed from scratch, not the recursive one
    r = np.asarray(b) - np.asarray(system.matvec(x))
    assert np.linalg.norm(r) / np.linalg.norm(np.asarray(b)) == pytest.approx(
        float(info.residual), rel=1e-6, abs=1e-14)


def test_cg_reports_non_convergence(captured):
    _, _, seen = captured
    solve = _pressure.make_cg_solve(rtol=1e-12, maxiter=3)
    _, info = solve(seen["system"], seen["b"], jnp.zeros_like(seen["b"]))
    assert int(info.iterations) == 3
    assert not bool(info.converged)
