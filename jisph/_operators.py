"""SPH operators of Farmani et al. (2019), eqs. (5)-(9), on a dense pair table ``pairs[R, K]``.

Every operator is a gather over the table followed by a row sum; padded slots (index N) are
masked to zero. The table may cover only R ≤ N consecutive particles from row `start` (the
fluid rows, for the terms that only fluid needs, or the solid rows with their fluid neighbours:
see `_neighbors.NeighborSpec.fluid_rows` and `_neighbors.SolidPairs`); per-particle inputs are
always ``[N]`` and results are ``[R]``. All particles have the same mass m = ρ0 dr², so
every pair coefficient that the paper writes symmetrically is symmetric to the last bit
(|r_ij| = |r_ji| exactly in floating point), which makes the PPE operator exactly symmetric.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import _kernels as K


def gather(x, idx):
    """x[idx] with the padding index N mapped to zeros."""
    return jnp.take(x, idx, axis=0, mode="fill", fill_value=0)


@dataclasses.dataclass(frozen=True)
class Pairs:
    """Geometry of the pair table at one set of positions.

    Attributes:
      idx: ``[R, K]`` neighbour indices (padding = N) of the R particles from row `start`.
      mask: ``[R, K]`` 1.0 on real pairs, 0.0 on padding.
      rij: ``[R, K, 2]`` r_i − r_j.
      r2: ``[R, K]`` |r_ij|².
      w: ``[R, K]`` W(|r_ij|, h).
      f: ``[R, K]`` F = W'/r, so ∇_i W_ij = rij · F.
      start: (static) the particle of the first row.
    """

    idx: jax.Array
    mask: jax.Array
    rij: jax.Array
    r2: jax.Array
    w: jax.Array
    f: jax.Array
    start: int = 0

    @property
    def rows(self) -> int:
        return self.idx.shape[0]

    def own(self, x):
        """The rows' own entries of a per-particle array ``x[N, ...]``: ``x[start:start + R]``."""
        return x[self.start: self.start + self.rows]

    def head(self, rows: int) -> "Pairs":
        """The table of the first `rows` rows (a static slice)."""
        return jax.tree_util.tree_map(lambda a: a[:rows], self)


jax.tree_util.register_dataclass(Pairs, data_fields=["idx", "mask", "rij", "r2", "w", "f"],
                                 meta_fields=["start"])


def pairs(idx, position, h, start: int = 0) -> Pairs:
    """Pair geometry of the table `idx` whose rows are the particles from row `start`."""
    n = position.shape[0]
    mask = (idx < n).astype(position.dtype)
    rij = position[start: start + idx.shape[0], None, :] - gather(position, idx)
    r2 = jnp.sum(rij * rij, axis=-1) * mask
    r = K.safe_norm(r2)
    w = K.w(r, h) * mask
    f = K.f(r, h) * mask
    return Pairs(idx, mask, rij, r2, w, f, start)


def summation_density(p: Pairs, m, h):
    """ρ_i = Σ_j m_j W_ij, self term included (eqs. 5, 12, 16)."""
    return m * (K.sigma(h) + jnp.sum(p.w, axis=1))


def pressure_gradient(p: Pairs, m, pressure, rho):
    """(1/ρ_i)∇P_i = Σ_j m (P_j/ρ_j² + P_i/ρ_i²) ∇_i W_ij (eq. 6). Returns ``[R, 2]``."""
    a = pressure / rho**2
    coef = m * (gather(a, p.idx) + p.own(a)[:, None]) * p.f
    return jnp.sum(coef[..., None] * p.rij, axis=1)


def divergence(p: Pairs, m, velocity, rho, form: str = "difference"):
    """∇·u_i on the pair table (eq. 7).

    form="paper": ρ_i Σ_j m (u_i/ρ_i² + u_j/ρ_j²)·∇_i W_ij, as printed (eq. 7); not zero for a
      uniform velocity near a free surface.
    form="difference": (1/ρ_i) Σ_j m (u_j − u_i)·∇_i W_ij, exact for uniform and linear fields
      in the bulk and zero for a rigid translation everywhere.
    """
    uj = gather(velocity, p.idx)
    if form == "difference":
        du = uj - p.own(velocity)[:, None, :]
        return m / p.own(rho) * jnp.sum(jnp.sum(du * p.rij, axis=-1) * p.f, axis=1)
    if form == "paper":
        rho_j = jnp.where(p.mask > 0, gather(rho, p.idx), 1.0)
        rho_i = p.own(rho)
        s = p.own(velocity)[:, None, :] / rho_i[:, None, None] ** 2 + uj / rho_j[..., None] ** 2
        s = s * p.mask[..., None]
        return m * rho_i * jnp.sum(jnp.sum(s * p.rij, axis=-1) * p.f, axis=1)
    raise ValueError(f"divergence form must be 'difference' or 'paper', got {form!r}")


def normal_divergence(p: Pairs, m, velocity, rho, normal):
    """The difference divergence with only the velocity differences along n_i:
    (1/ρ_i) Σ_j m ((u_j − u_i)·n_i)(n_i·∇_i W_ij). For wall rows (n_i the wall normal) it
    keeps what compresses or opens the fluid against the wall and drops tangential sliding
    past the discrete wall particles."""
    du = gather(velocity, p.idx) - p.own(velocity)[:, None, :]
    n = p.own(normal)[:, None, :]
    dn = jnp.sum(du * n, axis=-1) * jnp.sum(n * p.rij, axis=-1)
    return m / p.own(rho) * jnp.sum(dn * p.f, axis=1)


def laplacian_weights(p: Pairs, m, rho, eta):
    """a_ij ≥ 0 with ∇·((1/ρ)∇P)_i = −Σ_j a_ij (P_i − P_j) (eq. 8).

    a_ij = −8 m / (ρ_i + ρ_j)² · r_ij·∇_i W_ij / (|r_ij|² + η²); r_ij·∇_i W_ij = |r_ij|² F ≤ 0.
    """
    rho_sum = p.own(rho)[:, None] + gather(rho, p.idx)
    rho_sum = jnp.where(p.mask > 0, rho_sum, 1.0)
    return laplacian_weight(p.r2, p.f, rho_sum, m, eta)


def laplacian_weight(r2, f, rho_sum, m, eta):
    """a_ij of eq. (8) from |r_ij|², F_ij and ρ_i + ρ_j (any shape; see `laplacian_weights`)."""
    return -8.0 * m * r2 * f / (rho_sum**2 * (r2 + eta**2))


def viscous_acceleration(p: Pairs, m, velocity, rho, mu, eta):
    """((μ/ρ)∇²u)_i = Σ_j 4 m (μ_i + μ_j) r_ij·∇_i W_ij / ((ρ_i+ρ_j)²(|r_ij|²+η²)) u_ij (eq. 9).

    With uniform μ: (μ/ρ)∇²u_i = −μ Σ_j a_ij (u_i − u_j) in terms of `laplacian_weights`.
    Wall and dummy velocities are zero, which imposes no slip.
    """
    a = laplacian_weights(p, m, rho, eta)
    du = p.own(velocity)[:, None, :] - gather(velocity, p.idx)
    return -mu * jnp.sum(a[..., None] * du, axis=1)


def concentration_gradient(p: Pairs, m, rho, h, dr, r_tensile=0.2, n_tensile=4):
    """∇C_i = Σ_j (m/ρ_j) (1 + R (W_ij/W(dr))^n) ∇_i W_ij, Lind et al. (2012), eq. (17)-(18).

    The bracket (R = 0.2, n = 4) is their anti-clustering correction. Returns ``[R, 2]``.
    """
    rho_j = jnp.where(p.mask > 0, gather(rho, p.idx), 1.0)
    w_dr = K.w(jnp.asarray(dr, p.w.dtype), h)
    corr = 1.0 + r_tensile * (p.w / w_dr) ** n_tensile
    coef = (m / rho_j) * corr * p.f * p.mask
    return jnp.sum(coef[..., None] * p.rij, axis=1)


def position_divergence(p: Pairs, m, rho):
    """∇·r_i = −Σ_j (m/ρ_j) r_ij·∇_i W_ij, 2 for a complete support in 2D and less where the
    support is cut (the free-surface test of Lee et al. 2008). Returns ``[R]``."""
    rho_j = jnp.where(p.mask > 0, gather(rho, p.idx), 1.0)
    return -jnp.sum((m / rho_j) * p.r2 * p.f * p.mask, axis=1)

