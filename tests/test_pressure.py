"""PPE operator: symmetric positive definite on a real wall + free-surface configuration; the
CG meets its tolerance and agrees with an independent dense solve."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import Simulation
from jisph import _pressure


def _record_ppe(config, spec, sim, solids=None):
    """The PPE (system, b, x0) that the next step of `sim` solves, with `config`; the step is
    compiled (run op by op it took 36 of a capture's 60 s)."""

    def captured_step(carry, params, t):
        seen = {}

        def recording(system, b, x0):
            seen.update(system=system, b=b, x0=x0)
            return jisph.dense_solve(system, b)

        step = jisph.make_step(config, spec, sim.pair_capacity, solve=recording, solids=solids)
        step(carry, params, t)
        return seen

    return jax.jit(captured_step)((sim.state, sim.nbrs, jnp.asarray(0, jnp.int32)), sim.params,
                                  jnp.asarray(1.0))


_CAPTURED = {}


def _capture(laplacian, dr=0.005, static_solids=False, **config):
    """Run a small dam break a few steps, then capture the PPE of the next step (with the
    solid-solid pairs in the per-step table, or found once: `_neighbors.SolidPairs`). Shared
    between the tests of this module that ask for the same configuration (read only)."""
    if laplacian == "projection":  # the stages D∘G admits (the flood scheme's are Brookshaw's)
        config = {"dummy_pressure": "copy", "wall_source": "full", "free_surface": "smooth",
                  **config}
    key = (laplacian, dr, static_solids, tuple(sorted(config.items())))
    if key not in _CAPTURED:
        scene = jisph.column_collapse(a=0.05, dr=dr, tank_length=0.2, laplacian=laplacian,
                                      **config)
        sim = Simulation.from_scene(scene, chunk_steps=16)
        sim.advance(0.02)  # motion, a free surface and wetted walls
        seen = _record_ppe(scene.config, scene.spec, sim,
                           sim.solids if static_solids else None)
        _CAPTURED[key] = (scene, sim, seen)
    return _CAPTURED[key]


@pytest.fixture(scope="module", params=["projection", "projection-kernel", "brookshaw",
                                        "brookshaw-static-solids"])
def captured(request):
    """The PPE of each operator; "projection-kernel": no Dirichlet rows at all (the free
    surface carried by the truncated kernel support), which must still be definite."""
    extra = ({"free_surface": "kernel", "projection_stabilisation": 1e-3}
             if "kernel" in request.param else {})
    if request.param.startswith("brookshaw"):  # the same captures as the two-level tests'
        extra["preconditioner"] = "two_level"
    return _capture(request.param.split("-")[0], static_solids="static" in request.param,
                    **extra)


def test_static_solid_pairs_give_the_same_operator():
    """The PPE with the solid-solid pairs found once and folded onto the wall particles
    (`SolidPairs`) is the operator of the one-table form: same dense matrix, right-hand
    side, diagonal and coarse matrix; and the per-step tables are smaller."""
    runs = [_capture("brookshaw", static_solids=f, preconditioner="two_level")
            for f in (False, True)]
    (_, sim, full), (_, _, split) = runs
    a, b = full["system"], split["system"]
    # the solid rows (wall line, dummies) in one table after the fluid rows'
    assert len(b.solid_idx) == 1 and a.solid_idx == ()
    nf = b.idx.shape[0]
    assert b.solid_start == (nf,) and b.solid_idx[0].shape[0] == len(b.s) - nf
    da, db = (np.asarray(_pressure.dense_matrix(x)) for x in (a, b))
    scale = np.abs(da).max()
    assert (np.abs(da) > 1e-9 * scale).sum() > 3000  # a real operator (482 rows)
    np.testing.assert_allclose(db, da, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(np.asarray(split["b"]), np.asarray(full["b"]), rtol=0,
                               atol=1e-12 * np.abs(np.asarray(full["b"])).max())
    np.testing.assert_allclose(np.asarray(b.diagonal()), np.asarray(a.diagonal()), rtol=1e-13)
    ca, cb = np.asarray(a.coarse_matrix()), np.asarray(b.coarse_matrix())
    np.testing.assert_allclose(cb, ca, rtol=0, atol=1e-13 * np.abs(ca).max())
    # the mat-vec's slots: fluid rows x K + solid rows x (their widest block's slots, the
    # solid blocks merged into one table) < all rows x K (measured 0.85 in this small tank,
    # whose solid rows are 59 % of all)
    assert b.idx.size + sum(t.size for t in b.solid_idx) < 0.9 * a.idx.size
    solids = sim.solids
    kind = np.asarray(sim.state.kind)
    assert np.all(kind[np.asarray(solids.i)] != 0) and np.all(kind[np.asarray(solids.j)] != 0)
    r0, nr, _ = solids.blocks[solids.wall_block]
    assert np.all(kind[r0:r0 + nr] == int(jisph.Kind.WALL))
    partner = np.asarray(solids.wall_idx)
    assert np.all(kind[partner[partner < len(kind)]] == int(jisph.Kind.WALL))


def test_folded_mat_vec_is_the_same_operator():
    """The mat-vec folded into gathers over per-step weights (`PPESystem.fold`, decisions.md
    D13: the copy map, the surface weights and the exterior term inside the weights, on the
    fluid rows and the solid rows) applies the same operator as the unfolded tables, to
    rounding, and so does the transpose that the adjoint solve applies."""
    _, sim, seen = _capture("brookshaw", static_solids=True, preconditioner="two_level")
    sy = seen["system"]
    assert sy.fold_col is not None and sy.ext is not None
    plain = dataclasses.replace(sy, fold_col=None, fold_w=None, fold_d=None)
    s, f = np.asarray(sy.s), sy.idx.shape[0]
    kind = np.asarray(sim.state.kind)
    # rows the weights change: a Dirichlet fluid row, and dry wall rows (measured 1 and 55)
    assert np.any(s[:f] < 1) and np.any((s[f:] < 1) & (kind[f:] == int(jisph.Kind.WALL)))
    x = jnp.asarray(np.random.default_rng(0).standard_normal(s.shape[0]))
    ya, yb = np.asarray(sy.matvec(x)), np.asarray(plain.matvec(x))
    assert np.abs(yb).max() > 0
    np.testing.assert_allclose(ya, yb, rtol=0, atol=1e-13 * np.abs(yb).max())
    ta = np.asarray(jax.linear_transpose(sy.matvec, x)(x)[0])
    tb = np.asarray(jax.linear_transpose(plain.matvec, x)(x)[0])
    np.testing.assert_allclose(ta, tb, rtol=0, atol=1e-13 * np.abs(tb).max())


def test_slot_major_tables_apply_the_same_operator():
    """From `SLOT_MAJOR_MIN_ROWS` fluid rows (or asked for) the folded tables are stored
    [K, rows] and summed slot by slot (decisions.md D19): the same mat-vec and transpose as
    the row-major fold and as the unfolded tables, to rounding."""
    sy = _capture("brookshaw", static_solids=True, preconditioner="two_level")[2]["system"]
    assert not sy.slot_major  # this small tank is below the size
    plain = dataclasses.replace(sy, fold_col=None, fold_w=None, fold_d=None)
    assert plain.fold().slot_major == sy.slot_major  # the default: by size
    slot = plain.fold(slot_major=True)
    assert slot.slot_major
    assert [c.shape for c in slot.fold_col] == [c.shape[::-1] for c in sy.fold_col]
    x = jnp.asarray(np.random.default_rng(1).standard_normal(sy.s.shape[0]))
    for a, b in ((slot.matvec, sy.matvec), (slot.matvec, plain.matvec)):
        ya, yb = np.asarray(a(x)), np.asarray(b(x))
        np.testing.assert_allclose(ya, yb, rtol=0, atol=1e-13 * np.abs(yb).max())
        ta = np.asarray(jax.linear_transpose(a, x)(x)[0])
        tb = np.asarray(jax.linear_transpose(b, x)(x)[0])
        np.testing.assert_allclose(ta, tb, rtol=0, atol=1e-13 * np.abs(tb).max())


@pytest.mark.parametrize("static_solids", [False, True])
def test_pair_tables_index_at_most_the_padding(static_solids):
    """The Brookshaw mat-vec gathers its columns without bounds handling (`row_laplacian`):
    every index of every pair table lies in [0, N], N being the padding."""
    sy = _capture("brookshaw", static_solids=static_solids, preconditioner="two_level")[2][
        "system"]
    n = sy.s.shape[0]
    for _, idx, _ in sy.blocks():
        idx = np.asarray(idx)
        assert idx.min() >= 0 and idx.max() <= n
        assert (idx == n).any()  # padding is present, so the appended zero is exercised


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


@pytest.fixture(scope="module")
def two_level():
    scene, sim, seen = _capture("brookshaw", preconditioner="two_level")
    assert seen["system"].agg is not None
    return seen["system"], seen["b"]


def test_coarse_matrix_is_the_galerkin_product(two_level):
    """A_c = R A Rᵀ with R[I, k] = s_k [agg_k = I], against the dense A."""
    system, _ = two_level
    a = np.asarray(_pressure.dense_matrix(system))
    agg, s, n = np.asarray(system.agg), np.asarray(system.s), system.n_agg
    r = np.zeros((n, len(s)))
    r[agg, np.arange(len(s))] = s
    ref = r @ a @ r.T
    used = np.diag(ref) > 1e-12 * np.diag(ref).max()
    assert used.sum() >= 10  # several aggregates carry unknowns
    ac = np.asarray(system.coarse_matrix())
    np.testing.assert_allclose(ac[np.ix_(used, used)], ref[np.ix_(used, used)], rtol=0,
                               atol=1e-10 * np.abs(ref).max())
    # the aggregates with no weight are decoupled with a unit diagonal
    np.testing.assert_array_equal(ac[~used][:, ~used], np.eye((~used).sum()))
    assert not ac[~used][:, used].any()


def _iterations(system, b, check=True):
    """CG iterations to 1e-10 with the two-level preconditioner and with Jacobi alone, each
    checked against a dense solve."""
    solve = jax.jit(_pressure.make_cg_solve(rtol=1e-10, maxiter=5000))
    x_ref = np.linalg.solve(np.asarray(_pressure.dense_matrix(system)), np.asarray(b)) \
        if check else None
    its = {}
    for name, sysm in (("two_level", system),
                       ("jacobi", dataclasses.replace(system, agg=None, n_agg=0))):
        x, info = solve(sysm, b, jnp.zeros_like(b))
        assert bool(info.converged)
        if check:
            np.testing.assert_allclose(np.asarray(x), x_ref, rtol=0,
                                       atol=1e-7 * np.abs(x_ref).max())
        its[name] = int(info.iterations)
    return its


def test_two_level_preconditioner_is_spd_and_solves_the_same_system(two_level):
    system, b = two_level
    n = system.s.shape[0]
    m = jax.vmap(_pressure.preconditioner(system), in_axes=1, out_axes=1)(jnp.eye(n))
    m = np.asarray(m)
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-12 * np.abs(m).max())
    assert np.linalg.eigvalsh(0.5 * (m + m.T)).min() > 0
    its = _iterations(system, b)
    assert its["two_level"] < its["jacobi"], its  # measured: 39 against 60


def test_two_level_iterations_do_not_grow_with_resolution(two_level):
    """Jacobi-PCG needs O(1/dr) iterations (√κ, κ ~ 1/dr²); with a coarse level of aggregates
    a fixed number of particles wide, κ stays bounded. Measured at dr = 5, 2.5, 1.25 mm:
    Jacobi 60, 116, 236; two-level 39, 41, 49."""
    coarse = _iterations(*two_level, check=False)
    # aggregates of the same width in dr at both spacings (the property under test): at
    # dr = 2.5 mm the default cap of 64 aggregates would widen them (decisions.md D14)
    _, _, seen = _capture("brookshaw", dr=0.0025, preconditioner="two_level", coarse_size=512)
    fine = _iterations(seen["system"], seen["b"], check=False)
    assert fine["jacobi"] / coarse["jacobi"] > 1.7, (coarse, fine)  # theory: 2
    assert fine["two_level"] / coarse["two_level"] < 1.2, (coarse, fine)  # theory: 1
    assert fine["two_level"] < fine["jacobi"] / 2, fine


def test_too_few_aggregates_merge_but_still_solve(two_level):
    """More occupied cells than n_max: the last ones share an aggregate; the solve is unchanged."""
    system, b = two_level
    agg, used = _pressure.aggregates(jnp.asarray(np.random.default_rng(1).uniform(
        0, 1, (system.s.shape[0], 2))), system.s > 0, 0.05, 4)
    assert int(used) == 4 and int(jnp.max(agg)) == 3
    coarse = dataclasses.replace(system, agg=agg, n_agg=4)
    x, info = _pressure.make_cg_solve(rtol=1e-10, maxiter=5000)(coarse, b, jnp.zeros_like(b))
    x_ref = np.linalg.solve(np.asarray(_pressure.dense_matrix(system)), np.asarray(b))
    assert bool(info.converged)
    np.testing.assert_allclose(np.asarray(x), x_ref, rtol=0, atol=1e-7 * np.abs(x_ref).max())


def test_two_level_needs_brookshaw_and_auto_picks_by_size():
    from jisph._step import AUTO_TWO_LEVEL_MIN, uses_two_level

    projection = dict(laplacian="projection", dummy_pressure="copy", free_surface="kernel",
                      wall_source="full")
    with pytest.raises(ValueError, match="two_level.*brookshaw"):
        jisph.scene_config(0.01, preconditioner="two_level", **projection)
    auto, proj = jisph.SceneConfig(dr=0.01), jisph.scene_config(0.01, **projection)
    assert auto.preconditioner == "auto"
    assert uses_two_level(auto, AUTO_TWO_LEVEL_MIN)
    assert not uses_two_level(auto, AUTO_TWO_LEVEL_MIN - 1)
    assert not uses_two_level(proj, 10 ** 6)
    assert not uses_two_level(jisph.SceneConfig(dr=0.01, preconditioner="jacobi"), 10 ** 6)
    assert uses_two_level(jisph.SceneConfig(dr=0.01, preconditioner="two_level"), 10)


def test_two_level_solve_vmaps_and_differentiates(two_level):
    """Batched (as in simulate_batch) and reverse-mode through `custom_linear_solve`: the
    gradient of |x(b)|² matches central differences (exact for a quadratic, up to the CG's
    tolerance; measured 5e-6 relative)."""
    system, b = two_level
    solve = _pressure.make_cg_solve(1e-10, 5000)
    x1, _ = solve(system, b, jnp.zeros_like(b))
    bs = jnp.stack([b, 2.0 * b])
    batch = jax.tree_util.tree_map(lambda v: jnp.stack([v, v]), system)
    xs, info = jax.jit(jax.vmap(solve))(batch, bs, jnp.zeros_like(bs))
    assert np.all(np.asarray(info.converged))
    np.testing.assert_allclose(np.asarray(xs[1]), 2.0 * np.asarray(x1), rtol=0,
                               atol=1e-8 * float(jnp.max(jnp.abs(x1))))
    f = lambda bb: jnp.sum(solve(system, bb, jnp.zeros_like(bb))[0] ** 2)  # noqa: E731
    v = jnp.asarray(np.random.default_rng(0).normal(size=b.shape)) * (system.s > 0)
    fd = (f(b + 1e-6 * v) - f(b - 1e-6 * v)) / 2e-6
    assert float(jax.grad(f)(b) @ v) == pytest.approx(float(fd), rel=1e-4)


def test_compression_source_is_the_density_term_of_compressed_particles_only():
    """source="compression" adds α (ρ0 − ρ*)/(ρ0 Δt²) where ρ* > ρ0 and nothing elsewhere: on
    fluid rows its right-hand side differs from "divergence_free" by the positive part of the
    "mixed" one's difference (b = −s (rhs), and the density term is −s α (ρ0 − ρ*)/(ρ0 Δt²))."""
    import dataclasses

    scene = jisph.column_collapse(a=0.05, dr=0.005, tank_length=0.2)
    sim = Simulation.from_scene(scene, chunk_steps=16)
    sim.advance(0.02)
    b = {}
    for source in ("divergence_free", "mixed", "compression"):
        config = dataclasses.replace(scene.config,
                                     scheme=scene.config.scheme.replace(source=source))
        b[source] = np.asarray(_record_ppe(config, scene.spec, sim)["b"])
    fluid = np.asarray(scene.state.kind) == int(jisph.Kind.FLUID)
    d_mixed = (b["mixed"] - b["divergence_free"])[fluid]
    d_comp = (b["compression"] - b["divergence_free"])[fluid]
    assert np.sum(d_mixed > 1e-9 * np.abs(d_mixed).max()) > 10  # compressed particles
    assert np.sum(d_mixed < -1e-9 * np.abs(d_mixed).max()) > 10  # under-dense ones
    np.testing.assert_allclose(d_comp, np.maximum(d_mixed, 0.0), rtol=1e-9,
                               atol=1e-12 * np.abs(d_mixed).max())
