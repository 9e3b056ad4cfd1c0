"""Stage functions of the step that a `Scheme` chooses between (decisions.md D1-D6).

Each is pure, takes arrays and `Params`, and is selected by a static string of the scheme at
trace time; `_step.make_step` composes them in the order of its docstring.

    surface_weight    free-surface rule (11), hard or smoothed                          (D5)
    surface_band      particles within 2h of the free surface
    ppe_source        right-hand side of the PPE: (19), divergence-free, mixed, relaxed (D2)
    dummy_offset      hydrostatic dummy pressures, P_d − P_w = ρ0 (g − a_w)·(x_d − x_w)  (D3)
    shift             Fickian shifting with the Taylor correction of the velocity       (D4)
    wall_shear        quadratic wall friction τ = ρ C_f |u_t| u_t                         (D11)
    next_time_step    eq. (10) as printed, or the adaptive rule                        (D6)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _kernels as K
from . import _operators as ops
from ._state import Kind, Params

# ∇·r of a complete kernel support is 2 in 2D; Lee et al. (2008) mark the free surface where it
# falls below 1.5. The ramp is [DIVR_LO, DIVR_HI]: measured on the still tank (dr = 0.02) the
# surface row sits at 1.42-1.57, the second row at 2.04-2.10, the bulk at 1.98-2.00. Used for
# the surface band of the "exterior" and "kernel" rules, which detect no surface themselves.
DIVR_LO, DIVR_HI = 1.4, 1.7


def smoothstep(x):
    """C¹ ramp: 0 for x ≤ 0, 1 for x ≥ 1, 3t² − 2t³ between."""
    t = jnp.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def surface_weight(rho_star, rho_ref, params: Params, rule: str):
    """Weight s_i of the interior: 1 inside the fluid, 0 on the free surface (eq. 11).

    hard: s = 1[ρ* ≥ β ρ0_i]. smooth and exterior: a C¹ smoothstep of x = (ρ* − β ρ0_i)/(ε
    ρ0_i) over −1 ≤ x ≤ 1, exactly 1 in the bulk and exactly 0 well below the threshold; it
    tends to the hard rule as ε → 0 (with the hard rule d(loss)/dβ is zero almost everywhere).
    With "exterior" the operator itself holds the cut part of every support at P = 0, so
    rule (11) only needs to catch what has too little support for that (spray, the tip of a
    thin film): the flood scheme's β = 0.7 lies below the 0.79 ρ0 of a flat surface row
    (decisions.md D5). kernel: 1 everywhere (`Scheme.free_surface`).
    """
    if rule == "kernel":
        return jnp.ones_like(rho_star)
    if rule == "hard":
        return (rho_star >= params.beta * rho_ref).astype(rho_star.dtype)
    x = (rho_star - params.beta * rho_ref) / (params.surface_width * rho_ref)
    return smoothstep(0.5 * (x + 1.0))


def divr_weight(divr):
    """The smoothed ∇·r test: 0 where ∇·r ≤ DIVR_LO (a cut support), 1 from DIVR_HI."""
    return smoothstep((divr - DIVR_LO) / (DIVR_HI - DIVR_LO))


def surface_band(tables, surf):
    """``[N]`` weight of being within 2h of a free-surface particle: the max of `surf` (1 on
    the free surface, 0 inside) over the support, own entry included."""
    out = []
    for t in tables:
        near = jnp.max(jnp.where(t.mask > 0, ops.gather(surf, t.idx), 0.0), axis=1)
        out.append(jnp.maximum(near, t.own(surf)))
    return jnp.concatenate(out)


def ppe_source(source: str, div, rho_star, rho_ref, solid, dt, params: Params, h, band=None):
    """The PPE right-hand side rhs_i with ∇·((1/ρ)∇P)_i = rhs_i (eqs. 17-19).

    div: ∇·u* on every row (None for "density_invariant"). Solids get no density term (their
    support is partial). "relaxed" (decisions.md D2): the continuity equation after the
    correction reads Dρ/Dt = (ρ0 − ρ)/τ, so a density error decays over τ =
    Params.density_relaxation · √(h/g), whatever Δt is (the "mixed" source's α per step is a
    relaxation time of Δt/α, which halves when Δt halves). In the surface band (`band`, 1 near
    the free surface) only compression is corrected: the rows under a free surface are
    under-dense by the cut of their support, not by expansion, and a deficit term there pulls
    them into tension (TRAPS.md).
    """
    rhs = jnp.zeros_like(rho_star)
    if source != "density_invariant":
        rhs = rhs + div / dt
    if source == "divergence_free":
        return rhs
    err = (rho_ref - rho_star) / rho_ref  # > 0 under-dense, < 0 compressed
    if source == "relaxed":
        tau = params.density_relaxation * jnp.sqrt(h / jnp.maximum(params.g, 1e-30))
        err = jnp.where(band > 0, jnp.minimum(err, 0.0) * band + err * (1.0 - band), err)
        drho = err / (dt * jnp.maximum(tau, dt))  # at most the whole error in one step
    else:
        alpha = 1.0 if source == "density_invariant" else params.source_relaxation
        if source == "compression":
            err = jnp.minimum(err, 0.0)
        drho = alpha * err / (dt * dt)  # (19)
    return rhs + jnp.where(solid, 0.0, drho)


def dummy_offset(state, position, gvec, rho0, s, accel=None):
    """Hydrostatic dummy pressures (Adami et al. 2012, eq. 27 of theirs; decisions.md D3):
    ``c[N]`` with c_d = s_w ρ0 (g − a_w)·(x_d − x_w) on each dummy d of wall particle w, 0
    elsewhere, so that P = E q + c carries ∂P/∂n = ρ0 (g − a)·n through the wall layers
    instead of the copy's ∂P/∂n = 0. s_w (the wall's own weight) makes a dry wall's dummies 0
    with it. `accel`: ``[N, 2]`` wall accelerations (None: walls at rest or at constant
    velocity, as every wall and gate here)."""
    w = state.mirror
    d = position - position[w]
    acc = gvec[None, :] if accel is None else gvec[None, :] - accel[w]
    c = rho0 * jnp.sum(acc * d, axis=1) * s[w]
    return jnp.where(state.kind == Kind.DUMMY, c, 0.0)


def velocity_gradient(p, m, velocity, rho):
    """∇u_i = Σ_j (m/ρ_j)(u_j − u_i) ⊗ ∇_i W_ij, ``[R, 2, 2]`` (component a, derivative b)."""
    rho_j = jnp.where(p.mask > 0, ops.gather(rho, p.idx), 1.0)
    du = ops.gather(velocity, p.idx) - p.own(velocity)[:, None, :]
    gw = p.rij * (p.f * p.mask * m / rho_j)[..., None]
    return jnp.einsum("rka,rkb->rab", du, gw)


def shift(p, m, rho, velocity, band, params: Params, h, dr, dt):
    """Fickian particle shifting (Lind et al. 2012) at the strength of Skillen et al. (2013):
    δr_i = −D_i ∇C_i, D_i = A h |u_i| Δt, A = Params.shift_coefficient (decisions.md D4).

    In the surface band (`band` → 1) the component along ∇C (the surface normal) is removed,
    so the surface is never pushed outwards; the shift is capped at 0.1 dr; the velocity is
    carried to the new position by its Taylor expansion, u_i += (δr_i·∇)u_i. Rows are the
    table's (fluid) rows. Returns ``(δr[R, 2], δu[R, 2])``.
    """
    grad_c = ops.concentration_gradient(p, m, rho, h, dr)
    u = p.own(velocity)
    speed = jnp.sqrt(jnp.sum(u * u, axis=1, keepdims=True) + 1e-30)
    dr_shift = -params.shift_coefficient * h * speed * dt * grad_c
    nrm = grad_c / jnp.sqrt(jnp.sum(grad_c**2, axis=1, keepdims=True) + 1e-30)
    normal_part = jnp.sum(dr_shift * nrm, axis=1, keepdims=True) * nrm
    b = p.own(band)[:, None]
    dr_shift = dr_shift - b * normal_part
    cap = 0.1 * dr
    size = jnp.sqrt(jnp.sum(dr_shift**2, axis=1, keepdims=True) + 1e-30)
    dr_shift = dr_shift * jnp.minimum(1.0, cap / size)
    du = jnp.einsum("rab,rb->ra", velocity_gradient(p, m, velocity, rho), dr_shift)
    return dr_shift, du


def wall_shear(p, kind, normal, velocity, active, cf, dr, s_min):
    """Quadratic wall friction (decisions.md D11): each wall particle j stands for dr of wall,
    on which the fluid sliding past it exerts τ_j = ρ C_f |u_t| u_t (C_f =
    Params.friction_coefficient, u_t the velocity relative to the wall along it). That force is
    shared among the fluid particles in j's support by their kernel weight, so the fluid loses
    exactly Σ_j τ_j dr of momentum per unit span: particle i gets the acceleration
    a_i = −C_f Σ_j |u_t,ij| u_t,ij dr W_ij / S_j, S_j = Σ_k V_k W_kj over the fluid rows (V =
    dr²). S_j is held at least half of what a wall under water has (fluid on the lattice from
    dr off the wall line): where only spray touches a wall, the spray gets its share of a
    wetted wall's shear, not the whole wall's, and the shear grows from zero as a particle
    enters the support. Rows are the table's (fluid) rows; returns ``a[R, 2]``."""
    n = kind.shape[0]
    fluid_i = p.own(active & (kind == Kind.FLUID)).astype(p.w.dtype)
    wall = (ops.gather(kind, p.idx) == Kind.WALL).astype(p.w.dtype) * p.mask
    w = p.w * wall * fluid_i[:, None]
    s_j = jax.ops.segment_sum((dr * dr * w).ravel(), p.idx.ravel(), num_segments=n + 1)
    share = w * dr / jnp.maximum(ops.gather(s_j, p.idx), s_min)
    nrm = ops.gather(normal, p.idx)
    rel = p.own(velocity)[:, None, :] - ops.gather(velocity, p.idx)
    u_t = rel - jnp.sum(rel * nrm, axis=-1, keepdims=True) * nrm
    speed = jnp.sqrt(jnp.sum(u_t * u_t, axis=-1, keepdims=True) + 1e-30)
    return -cf * jnp.sum(share[..., None] * speed * u_t, axis=1)


def wetted_wall_sum(h, dr):
    """Σ_k V_k W(x_k − x_j) of a flat wall particle j under water: the fluid on the lattice
    rows dr, 2 dr, … off its wall line (the least a wetted wall of `wall_shear` has)."""
    i = jnp.arange(-4, 5, dtype=jnp.result_type(h))
    k = jnp.arange(1, 5, dtype=jnp.result_type(h))
    r = dr * jnp.sqrt(i[:, None] ** 2 + k[None, :] ** 2)
    return dr * dr * jnp.sum(K.w(r, h))


def next_time_step(rule: str, params: Params, dr, h, v_max, a_max, viscosity: bool,
                   dt_max=None):
    """Δt of the next step. "paper": 0.1 dr / max(v_max, u_ref), eq. (10) with its factor.
    "adaptive" (decisions.md D6): min(C dr / max(v_max, u_ref), 0.25 √(h / max(|a|max, g)),
    0.125 h² ρ0 / μ), C = Params.cfl. Not differentiated (a step size, not a state)."""
    if rule == "paper":
        dt = 0.1 * dr / jnp.maximum(v_max, params.u_ref)  # (10)
    else:
        dt = params.cfl * dr / jnp.maximum(v_max, params.u_ref)
        dt = jnp.minimum(dt, 0.25 * jnp.sqrt(h / jnp.maximum(a_max, params.g)))
    if viscosity:
        dt = jnp.minimum(dt, 0.125 * h * h * params.rho0 / jnp.maximum(params.mu, 1e-30))
    if dt_max is not None:
        dt = jnp.minimum(dt, dt_max)
    return jax.lax.stop_gradient(dt)
