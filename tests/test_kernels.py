"""Cubic-spline kernel: normalisation, moments on a lattice, antisymmetric gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jisph import _kernels as K


def lattice(dr, reach=4):
    k = np.arange(-reach, reach + 1)
    xx, yy = np.meshgrid(k * dr, k * dr)
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


@pytest.mark.parametrize("h_over_dr", [1.2, 1.5, 2.0])
def test_normalisation_and_moments(h_over_dr):
    dr = 0.01
    h = h_over_dr * dr
    r = lattice(dr, reach=5)
    d = jnp.linalg.norm(r, axis=1)
    v = dr * dr
    w = K.w(d, h)
    # zeroth moment: sum V W = 1 up to the lattice quadrature error of the cubic spline,
    # which is below 0.5 % for 1.2 <= h/dr <= 2 (0.02 % at the paper's h = 1.2 dr)
    err = abs(float(jnp.sum(v * w)) - 1.0)
    assert err < (5e-4 if h_over_dr == 1.2 else 5e-3)
    # first moment vanishes by symmetry
    np.testing.assert_allclose(np.asarray(jnp.sum(v * w[:, None] * r, axis=0)), 0.0, atol=1e-12)
    # gradient moment: sum V r_ij (x) grad_i W_ij = -I  with r_ij = 0 - r_j = -r
    gradw = r * K.f(d, h)[:, None]  # grad_i W at r_i - r_j = -r is (-r) F; r_ij = -r
    m = np.einsum("ka,kb->ab", -r, -gradw) * v
    np.testing.assert_allclose(m, -np.eye(2), atol=2e-2)


def test_gradient_antisymmetric_and_matches_autodiff():
    h = 0.012
    rng = np.random.default_rng(0)
    pts = rng.uniform(-2.5 * h, 2.5 * h, size=(200, 2))

    def w_of(x):
        return K.w(K.safe_norm(jnp.sum(x * x)), h)

    for x in pts:
        g_ad = np.asarray(jax.grad(w_of)(jnp.asarray(x)))
        g = x * float(K.f(jnp.linalg.norm(x), h))
        np.testing.assert_allclose(g, g_ad, rtol=1e-9, atol=1e-9)
        g_minus = -x * float(K.f(jnp.linalg.norm(-x), h))
        np.testing.assert_allclose(g_minus, -g, atol=1e-12)


def test_support_and_zero_distance_are_finite():
    h = 0.012
    assert float(K.w(jnp.asarray(2.0 * h), h)) == 0.0
    assert float(K.f(jnp.asarray(2.0 * h), h)) == 0.0
    # derivative at r = 0 (self and padding pairs) must be finite
    g = jax.grad(lambda d2: K.w(K.safe_norm(d2), h))(jnp.asarray(0.0))
    assert np.isfinite(float(g))
    assert np.isfinite(float(K.f(jnp.asarray(0.0), h)))


def test_lattice_density_close_to_rho0():
    rho = float(K.lattice_density(jnp.asarray(1.2), jnp.asarray(1000.0)))
    assert abs(rho - 1000.0) < 3.0


def test_host_kernel_is_the_traced_kernel():
    """`w(r, h, xp=numpy)` (the level, front and probe readings, on the host every sample) is
    the same formula as the traced kernel, and stays a numpy array (jax.numpy on host arrays
    of a new shape compiled anew at every sample: 564 compiles in 0.4 s of Buchner's tank)."""
    h = 0.012
    r = np.linspace(0.0, 2.5 * h, 301)
    host = K.w(r, h, xp=np)
    assert type(host) is np.ndarray
    np.testing.assert_allclose(host, np.asarray(K.w(jnp.asarray(r), h)), rtol=1e-13,
                               atol=1e-13 * K.sigma(h))  # XLA and numpy round near q = 2 apart
    assert host[-1] == 0.0 and host[0] == pytest.approx(K.sigma(h), rel=1e-15)
