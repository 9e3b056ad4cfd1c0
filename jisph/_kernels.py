"""Cubic-spline kernel (Monaghan 1992), 2D, support 2h.

    W(q) = σ (1 − 1.5 q² + 0.75 q³)   0 ≤ q < 1
         = σ 0.25 (2 − q)³             1 ≤ q < 2,     q = r/h,  σ = 10 / (7π h²)

The gradient is returned through F(r) = W'(r)/r, so that ∇_i W_ij = r_ij F(|r_ij|): F is finite
at r = 0, which keeps the self/padding pairs free of 0/0 in value and in derivative.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

SUPPORT = 2.0  # kernel support radius in units of h


def sigma(h):
    return 10.0 / (7.0 * math.pi * h * h)


def safe_norm(d2):
    """sqrt(d2) with a finite derivative at d2 = 0 (the padding and self pairs)."""
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


def w(r, h, xp=jnp):
    """Kernel value W(r, h). `xp=numpy` evaluates it on the host (the level and front readings,
    `_reading`; decisions.md D7): jax.numpy on host arrays of a new shape compiles anew at
    every call."""
    q = r / h
    inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
    outer = 0.25 * xp.clip(2.0 - q, 0.0, None) ** 3
    return sigma(h) * xp.where(q < 1.0, inner, outer)


def f(r, h):
    """F(r) = W'(r) / r, so that ∇_i W(r_i − r_j) = (r_i − r_j) F(|r_i − r_j|); zero for q ≥ 2."""
    q = r / h
    inner = -3.0 + 2.25 * q
    q_out = jnp.where(q < 1.0, 1.0, q)  # avoid 1/q for q < 1 (branch not taken there)
    outer = -0.75 * jnp.clip(2.0 - q_out, 0.0) ** 2 / q_out
    return sigma(h) / (h * h) * jnp.where(q < 1.0, inner, outer)


def lattice_laplacian_sum(h_over_dr, eta_over_h, dr, m, rho, reach: int = 4):
    """Σ_j a_ij of eq. (8) over a full square lattice of spacing dr around a particle, with
    ρ_i = ρ_j = `rho` (any shape): what a particle with a complete support has, against which
    the exterior of a free surface is measured (`_pressure.PPESystem.ext`)."""
    k = jnp.arange(-reach, reach + 1, dtype=jnp.result_type(h_over_dr))
    kx, ky = jnp.meshgrid(k, k)
    r2 = ((kx**2 + ky**2) * dr * dr).ravel()
    h = h_over_dr * dr
    eta = eta_over_h * h
    s = jnp.sum(-8.0 * m * r2 * f(safe_norm(r2), h) / (r2 + eta**2))
    return s / (2.0 * rho) ** 2


def lattice_density(h_over_dr, rho0, reach: int = 4):
    """Summation density ρ_i = Σ m W on a full square lattice of spacing dr with m = ρ0 dr².

    This is the density a particle with complete kernel support has at the initial spacing; it
    differs from ρ0 by the kernel's discretisation error (about −0.3 % at h = 1.2 dr).
    Depends only on h/dr; differentiable in it.
    """
    k = jnp.arange(-reach, reach + 1, dtype=jnp.result_type(h_over_dr))
    kx, ky = jnp.meshgrid(k, k)
    r = jnp.sqrt(kx**2 + ky**2)  # in units of dr, with dr = 1
    return rho0 * jnp.sum(w(r, h_over_dr))
