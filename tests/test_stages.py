"""Each stage of the default scheme on its own (`jisph._stages`, decisions.md D2-D6): the source's
relaxation is independent of Δt and compression-only at the surface, the hydrostatic dummies
carry ∂P/∂y = −ρg through the wall layers, the exterior term vanishes in the bulk, shifting is
tangential at a flat surface and carries the velocity with it, the time-step rule takes the
smallest bound, the wall friction is its law per length of wetted wall (D11)."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import Simulation
from jisph import _geometry as geo
from jisph import _kernels as K
from jisph import _operators as ops
from jisph import _stages as stages
from jisph._state import Kind

RHO, G = 1000.0, 9.81


def _pairs(xy, dr, h):
    """A brute-force pair table of the points `xy` (every other point within 2h)."""
    n = len(xy)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    near = (d < K.SUPPORT * h) & ~np.eye(n, dtype=bool)
    k = near.sum(1).max()
    idx = np.full((n, k), n)
    for i in range(n):
        j = np.nonzero(near[i])[0]
        idx[i, :len(j)] = j
    return ops.pairs(jnp.asarray(idx), jnp.asarray(xy), h)


def test_relaxed_source_decays_density_over_tau_whatever_the_step():
    """rhs · Δt · τ is the density error for any Δt (the correction rate does not depend on
    the step); in the surface band only compression is corrected; solids get no density term;
    the divergence enters as ∇·u*/Δt."""
    p = jisph.Params.create(density_relaxation=1.0)
    h = 0.012
    tau = float(p.density_relaxation) * math.sqrt(h / float(p.g))
    rho_ref = jnp.full((4,), RHO)
    rho = jnp.array([1010.0, 990.0, 990.0, 1010.0])  # compressed, under-dense, ...
    band = jnp.array([0.0, 0.0, 1.0, 1.0])  # ... the last two in the surface band
    solid = jnp.zeros(4, bool)
    div = jnp.zeros(4)
    out = []
    for dt in (1e-3, 2.5e-4):
        rhs = stages.ppe_source("relaxed", div, rho, rho_ref, solid, dt, p, h, band)
        out.append(np.asarray(rhs) * dt * tau)
    np.testing.assert_allclose(out[0], out[1], rtol=1e-12)
    np.testing.assert_allclose(out[0], [-0.01, 0.01, 0.0, -0.01], rtol=1e-12, atol=1e-15)
    rhs = stages.ppe_source("relaxed", div + 2.0, rho, rho_ref, jnp.ones(4, bool), 1e-3, p, h,
                            band)
    np.testing.assert_allclose(np.asarray(rhs), 2.0 / 1e-3)  # solids: the divergence alone


def test_relaxed_source_restores_a_compressed_still_tank():
    """Still water packed 2 % too tight (spacing 0.98 dr, mass ρ0 dr²): the default scheme
    brings the bulk's mean density error down by more than half within 3 τ."""
    dr = 0.02
    scene = jisph.still_tank(length=0.4, depth=0.2, dr=dr)
    st = scene.state
    fluid = np.asarray(st.kind) == int(Kind.FLUID)
    x = np.asarray(st.position).copy()
    x[fluid] = x[fluid] * 0.98 + np.array([0.004, 0.0])  # pulled together, off the wall
    scene.state = st.replace(position=jnp.asarray(x))
    sim = Simulation.from_scene(scene, chunk_steps=64)
    h = float(scene.params.h_over_dr) * dr
    tau = float(scene.params.density_relaxation) * math.sqrt(h / G)

    def bulk_error(state):
        y = np.asarray(state.position)[:, 1]
        deep = fluid & (y < 0.1) & (y > 0.03)
        rho = np.asarray(state.density)[deep]
        return abs(rho.mean() / float(state.rho_ref[0]) - 1.0)

    sim.advance(0.002)
    e0 = bulk_error(sim.state)
    sim.advance(3 * tau)
    e1 = bulk_error(sim.state)
    assert e0 > 0.01  # 2 % tight: about 4 % in area
    assert e1 < 0.5 * e0, (e0, e1)


def test_hydrostatic_dummies_carry_the_weight_through_the_wall_layers():
    """After one step from rest in the still tank the pressure drops by ρ0 g dr per row from
    the dummy rows to the wall row below the bed (∂P/∂y = −ρ g, exactly), where the paper's
    copy gives every layer the wall's pressure (∂P/∂y = 0)."""
    scene = jisph.still_tank(length=0.4, depth=0.2, dr=0.02)
    for dummy, slope in (("hydrostatic", -RHO * G), ("copy", 0.0)):
        sc = jisph.still_tank(length=0.4, depth=0.2, dr=0.02, dummy_pressure=dummy)
        sim = Simulation.from_scene(sc, chunk_steps=1)
        st = sim.advance(float(sc.state.dt))
        x, p, k = (np.asarray(a) for a in (st.position, st.pressure, st.kind))
        col = (np.abs(x[:, 0] - 0.21) < 1e-9) & (k != int(Kind.FLUID)) & (x[:, 1] < 0)
        y, pc = x[col, 1], p[col]
        o = np.argsort(y)
        assert len(o) == 3  # the wall line and two dummy lines
        np.testing.assert_allclose(np.diff(pc[o]) / np.diff(y[o]), slope, atol=1e-6 * RHO * G)
    assert scene.config.dummy_pressure == "hydrostatic"  # the default's


def test_exterior_term_is_zero_in_the_bulk_and_holds_the_surface():
    """The exterior weight of the "exterior" rule (a full lattice's Σ a_ij minus the present)
    is zero to rounding inside a lattice and positive on its top row, about half the full sum
    there."""
    dr, h = 0.01, 0.012
    xy = geo.lattice_block(0.0, 0.2, 0.0, 0.1, dr)
    m = RHO * dr * dr
    p = _pairs(xy, dr, h)
    rho = jnp.full((len(xy),), RHO)
    a = ops.laplacian_weights(p, m, rho, 0.1 * h)
    full = float(K.lattice_laplacian_sum(1.2, 0.1, dr, m, RHO))
    ext = np.maximum(full - np.asarray(jnp.sum(a, axis=1)), 0.0) / full
    inner = (np.abs(xy[:, 0] - 0.1) < 0.05) & (np.abs(xy[:, 1] - 0.05) < 0.015)
    top = (xy[:, 1] > 0.1 - dr) & (np.abs(xy[:, 0] - 0.1) < 0.05)
    assert np.abs(ext[inner]).max() < 1e-12
    assert np.all((ext[top] > 0.3) & (ext[top] < 0.7))


def test_shifting_is_tangential_at_a_flat_surface_and_carries_the_velocity():
    """A disordered lattice moving in shear: in the surface band the shift has no component
    along the surface normal (y); inside it does; δu is the Taylor term (δr·∇)u, exact for the
    linear shear u = (γ y, 0); D ∝ |u| Δt, so nothing moves where nothing flows."""
    dr, h = 0.01, 0.012
    rng = np.random.default_rng(0)
    xy = geo.lattice_block(0.0, 0.3, 0.0, 0.1, dr)
    xy = xy + rng.uniform(-0.15, 0.15, xy.shape) * dr
    p = _pairs(xy, dr, h)
    m = RHO * dr * dr
    rho = ops.summation_density(p, m, h)
    gamma = 5.0
    u = jnp.stack([gamma * jnp.asarray(xy[:, 1]), jnp.zeros(len(xy))], 1)
    params = jisph.Params.create(shift_coefficient=2.0)
    top = xy[:, 1] > 0.1 - 2.5 * dr
    band = jnp.asarray(top.astype(float))
    d_x, d_u = stages.shift(p, m, rho, u, band, params, h, dr, 1e-3)
    d_x, d_u = np.asarray(d_x), np.asarray(d_u)
    grad_c = np.asarray(ops.concentration_gradient(p, m, rho, h, dr))
    nrm = grad_c / np.linalg.norm(grad_c, axis=1, keepdims=True)
    inside = ~top & (xy[:, 0] > 3 * h) & (xy[:, 0] < 0.3 - 3 * h) & (xy[:, 1] > 3 * h)
    assert np.abs(np.sum(d_x[top] * nrm[top], axis=1)).max() < 1e-12 * dr
    assert np.abs(d_x[inside]).max() > 1e-4 * dr  # the disorder is shifted inside
    assert np.linalg.norm(d_x, axis=1).max() <= 0.1 * dr * (1 + 1e-12)  # the cap
    # the Taylor correction δu_i = (∇u)_i δr_i with ∇u_i = Σ_j V_j (u_j − u_i) ⊗ ∇W_ij,
    # computed here by brute force; for the shear its ∂u_x/∂y is γ in the interior (within the
    # kernel's error on a disordered lattice)
    idx, un = np.asarray(p.idx), np.asarray(u)
    n = len(xy)
    vol = m / np.asarray(rho)
    grad = np.zeros((n, 2, 2))
    for i in range(n):
        for k, j in enumerate(idx[i]):
            if j < n:
                gw = np.asarray(p.rij)[i, k] * float(np.asarray(p.f)[i, k])
                grad[i] += vol[j] * np.outer(un[j] - un[i], gw)
    np.testing.assert_allclose(d_u, np.einsum("iab,ib->ia", grad, d_x), rtol=1e-9,
                               atol=1e-12 * np.abs(d_u).max())
    assert np.median(grad[inside, 0, 1]) == pytest.approx(gamma, rel=0.05)
    still, _ = stages.shift(p, m, rho, jnp.zeros_like(u), band, params, h, dr, 1e-3)
    assert np.abs(np.asarray(still)).max() < 1e-12 * dr


def test_adaptive_time_step_takes_the_smallest_bound():
    p = jisph.Params.create(cfl=0.2, u_ref=1.0, mu=1e-3)
    dr, h = 0.01, 0.012
    dt = float(stages.next_time_step("adaptive", p, dr, h, 2.0, 0.0, True))
    assert dt == pytest.approx(0.2 * dr / 2.0)  # velocity
    dt = float(stages.next_time_step("adaptive", p, dr, h, 0.1, 1e4, True))
    assert dt == pytest.approx(0.25 * math.sqrt(h / 1e4))  # acceleration
    dt = float(stages.next_time_step("paper", p, dr, h, 2.0, 1e4, True))
    assert dt == pytest.approx(0.1 * dr / 2.0)  # eq. (10): velocity only, its 0.1
    p = jisph.Params.create(cfl=0.2, u_ref=0.01, mu=10.0)
    dt = float(stages.next_time_step("adaptive", p, dr, h, 0.01, 0.0, True))
    assert dt == pytest.approx(0.125 * h * h * 1000.0 / 10.0)  # viscous


def _sliding_layer(u_wall=0.0, normal_speed=0.0):
    """Six lattice rows of fluid (40 columns) on a flat wall line that runs 6 dr past either
    end, fluid at (u0, normal_speed), the wall at (u_wall, 0)."""
    dr, h, u0 = 0.01, 0.012, 1.5
    fx, fy = np.meshgrid(np.arange(40) * dr, (np.arange(6) + 1) * dr, indexing="ij")
    fluid = np.stack([fx.ravel(), fy.ravel()], 1)
    wx = np.arange(-6, 46) * dr
    xy = np.concatenate([fluid, np.stack([wx, np.zeros_like(wx)], 1)])
    n, nf = len(xy), len(fluid)
    kind = jnp.asarray([Kind.FLUID] * nf + [Kind.WALL] * (n - nf))
    vel = np.zeros((n, 2))
    vel[:nf] = (u0, normal_speed)
    vel[nf:, 0] = u_wall
    rows = _pairs(xy, dr, h).head(nf)
    return rows, kind, jnp.asarray(np.tile([0.0, 1.0], (n, 1))), jnp.asarray(vel), dr, h, fluid


def test_wall_shear_is_the_friction_law_per_length_of_wetted_wall():
    """Quadratic wall friction (decisions.md D11): under a sliding layer each length of wall
    takes ρ C_f |u|u from the fluid, exactly where the wall is wetted (its support's fluid share
    is above the floor of spray), along the wall only, from the two rows within the support."""
    cf = 0.004
    p, kind, normal, vel, dr, h, fluid = _sliding_layer()
    floor = 0.5 * stages.wetted_wall_sum(h, dr)
    a = np.asarray(stages.wall_shear(p, kind, normal, vel, jnp.ones(kind.shape[0], bool), cf,
                                     dr, floor))
    col = np.round(fluid[:, 0] / dr).astype(int)
    inner = (col >= 8) & (col < 32)  # columns whose wall particles all lie under the layer
    per_length = a[inner, 0].sum() * dr * dr / (24 * dr)  # force / (ρ · length)
    assert per_length == pytest.approx(-cf * 1.5**2, rel=1e-12)
    assert np.all(a[:, 1] == 0.0)  # along the wall only
    sheared = np.unique(np.round(fluid[np.abs(a[:, 0]) > 0, 1] / dr))
    assert sheared.tolist() == [1.0, 2.0]  # the rows within 2h = 2.4 dr
    # the whole layer: the wall particles just past its ends touch its corners and add their
    # share (2.1 % of the 40 columns' shear here)
    total = a[:, 0].sum() * dr * dr
    assert total == pytest.approx(-cf * 1.5**2 * 40 * dr, rel=0.05)


def test_wall_shear_acts_on_the_velocity_relative_to_the_wall_along_it():
    cf = 0.004
    for u_wall, v_n, want in ((1.5, 0.0, 0.0), (0.0, 0.7, None), (3.0, 0.0, "ahead")):
        p, kind, normal, vel, dr, h, fluid = _sliding_layer(u_wall, v_n)
        a = np.asarray(stages.wall_shear(p, kind, normal, vel, jnp.ones(kind.shape[0], bool),
                                         cf, dr, 0.5 * stages.wetted_wall_sum(h, dr)))
        if want == 0.0:  # moving with the wall: no shear
            assert np.abs(a).max() < 1e-12
        elif want is None:  # a normal velocity adds nothing: the same as without it
            p0, kind0, n0, vel0, *_ = _sliding_layer()
            a0 = np.asarray(stages.wall_shear(p0, kind0, n0, vel0,
                                              jnp.ones(kind.shape[0], bool), cf, dr,
                                              0.5 * stages.wetted_wall_sum(h, dr)))
            assert np.allclose(a, a0, rtol=1e-12, atol=0)
        else:  # a wall faster than the fluid drags it along
            assert np.all(a[:, 0] >= 0) and a[:, 0].max() > 0


def test_surface_band_holds_no_tension_and_leaves_the_bulk_alone():
    """`clamp_negative_pressure = "surface_band"` (decisions.md D22): water expanding
    everywhere (u = k (x − x_c)), with a 4 × 3 droplet lifted out of its surface, is pulled
    into tension by the projection. With the release the droplet (all of it in the band) keeps
    P ≥ 0, the flat surface row (band 0.94 there: the smooth ∇·r ramp) keeps at most a tenth
    of its tension, and the bulk more than 2h below the surface has the very pressures of the
    scheme without it (the same solve)."""
    dr, depth = 0.02, 0.2
    out = {}
    for clamp in (False, "surface_band"):
        scene = jisph.still_tank(length=0.4, depth=depth, dr=dr, wall_height=0.4,
                                 clamp_negative_pressure=clamp)
        st = scene.state
        fl = np.asarray(st.kind) == int(Kind.FLUID)
        x = np.asarray(st.position).copy()
        drop = fl & (np.abs(x[:, 0] - 0.2) < 1.6 * dr) & (x[:, 1] > depth - 3 * dr)
        x[drop, 1] += 4 * dr  # 1 dr of air under it: out of the surface's support
        u = np.where(fl[:, None], 2.0 * (x - np.array([0.2, 0.5 * depth])), 0.0)
        scene = dataclasses.replace(scene, state=st.replace(position=jnp.asarray(x),
                                                            velocity=jnp.asarray(u)))
        sim = Simulation.from_scene(scene, chunk_steps=1)
        sim.advance(1e-4)
        assert sim.steps >= 1
        out[clamp] = np.asarray(sim.state.pressure)
    y = x[:, 1]
    assert drop.sum() == 12
    top = fl & ~drop & (y > depth - 1.5 * dr) & (y < depth) & (np.abs(x[:, 0] - 0.2) > 4 * dr)
    # 2h below the notch the droplet left (its floor at 0.13 m) and the surface row
    bulk = fl & (y < depth - 6 * dr) & (y > dr) & (np.abs(x[:, 0] - 0.2) < 0.14)
    plain, band = out[False], out["surface_band"]
    print({"plain: droplet P min": plain[drop].min(), "top row": plain[top].min(),
           "released: top row": band[top].min(), "bulk P": (plain[bulk].min(), plain[bulk].max())})
    assert plain[drop].min() < -1.0 and plain[top].min() < -1.0  # tension without the release
    assert band[drop].min() >= 0.0
    assert band[top].min() >= 0.1 * plain[top].min()
    assert bulk.sum() > 20 and plain[bulk].min() < -1.0  # the bulk is in tension too, and keeps it
    np.testing.assert_array_equal(band[bulk], plain[bulk])
