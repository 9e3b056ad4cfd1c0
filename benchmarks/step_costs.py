"""Per-step cost breakdown of the ISPH step (issue 2 benchmark).

For dam breaks of about 5k, 20k and 80k particles in float32 and float64: time of each stage
(neighbour maintenance, density + viscosity, pruning + ρ*, PPE assembly, one CG mat-vec, the
whole CG with Jacobi and with the two-level preconditioner, the latter's per-step setup
(aggregation, coarse matrix, Cholesky), correction), CG iterations, particle-steps per second of
a scanned chunk, the mat-vec that CG applies in a run (the step as `Simulation` builds it, with
the static solid-solid pairs) against a scipy CSR mat-vec of the same matrix, the reduced A = S
Eᵀ L E S + I − S², measured in the same run (the JAX mat-vec per application inside a compiled
loop of 50, as CG applies it, timed in alternation with the CSR mat-vecs: the median of 11
per-round ratios; and as one jitted call, which adds a dispatch), and the pair tables' Laplacian
L alone against the CSR of L; the compile time of a 16-step chunk (``lower`` + ``compile`` of
the jitted chunk alone; the first chunk's wall time, which adds the neighbour allocation and
running its 16 steps, is reported apart), and the share of neighbour maintenance in a step: the
rebuild time times the rebuild frequency, plus the displacement check of every step. Rebuilds
are counted from the timed window's history: jax-md rebuilds when a particle has moved more than
half the skin since the last rebuild, and the largest displacement is bounded by the running sum
of v_max·dt, so the counted rebuilds (each time that sum passes skin/2) are an upper bound.

    python -m benchmarks.step_costs [--sizes 5000 20000 80000] [--dtypes float64 float32]

Writes benchmarks/results/step_costs.json and step_costs.png. Absolute times on a shared
2-core machine are noisy; compare ratios from one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import jisph
from jisph import _neighbors as nb
from jisph import _operators as ops
from jisph._pressure import row_laplacian, coarse_layout, make_cg_solve
from jisph._step import coarse_aggregates

from benchmarks._common import timings

OUT = pathlib.Path(__file__).resolve().parent / "results"


def timeit(fn, *args, reps=5):
    """Median seconds per call."""
    return timings(fn, *args, reps=reps)[1]


def scene_for(n_particles, dtype="float64", **config):
    # a column 1 x 2 (a = 1 m) in a 4 m tank; fluid is ~70 % of the particles at these sizes
    n_fluid = 0.75 * n_particles
    dr = math.sqrt(2.0 / n_fluid)
    return jisph.column_collapse(a=1.0, dr=dr, tank_length=4.0, dtype=dtype, **config), dr


def csr_matrices(system, dtype):
    """scipy CSR forms of a `PPESystem`: the reduced A = S Eᵀ (L + ext) E S + I − S² that CG
    solves, and the unreduced Laplacian L of its pair tables (L_ii = Σ_j a_ij, L_ij = −a_ij)."""
    import scipy.sparse as sp

    n = system.s.shape[0]
    rows, cols, vals = [], [], []
    for rs, ii, aa in system.blocks():
        ii, aa = np.asarray(ii), np.asarray(aa, np.float64)
        r = np.repeat(np.arange(rs.start, rs.start + ii.shape[0]), ii.shape[1])
        keep = ii.ravel() < n
        rows.append(r[keep])
        cols.append(ii.ravel()[keep])
        vals.append(aa.ravel()[keep])
    rows, cols, vals = map(np.concatenate, (rows, cols, vals))
    w = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    lap = (sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w).tocsr()
    mirror = np.asarray(system.mirror)
    e = sp.csr_matrix((np.ones(n), (np.arange(n), mirror)), shape=(n, n))
    s = np.asarray(system.s, np.float64)
    ext = lap
    if system.ext is not None:  # the cut supports held at P = 0 (free_surface = "exterior")
        ext = lap + sp.diags(np.asarray(system.ext, np.float64))
    a = (sp.diags(s) @ e.T @ ext @ e @ sp.diags(s) + sp.diags(1.0 - s * s)).tocsr()
    for m in (a, lap):
        m.eliminate_zeros()
    return a.astype(dtype), lap.astype(dtype)


def paired_times(jax_loop, args, loop, matrix, rounds=11):
    """Seconds per mat-vec of a JAX loop of `loop` applications and of a scipy CSR `matrix`,
    timed in alternation (one JAX call, then `loop` scipy mat-vecs, `rounds` times) so both see
    the same machine state; returns the medians and the median of the per-round ratios."""
    xv = np.ones(matrix.shape[0], dtype=matrix.dtype)
    jax.block_until_ready(jax_loop(*args))
    tj, tc = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        jax.block_until_ready(jax_loop(*args))
        tj.append((time.perf_counter() - t0) / loop)
        t0 = time.perf_counter()
        for _ in range(loop):
            matrix @ xv
        tc.append((time.perf_counter() - t0) / loop)
    med = lambda v: float(sorted(v)[len(v) // 2])  # noqa: E731
    return med(tj), med(tc), med([a / b for a, b in zip(tj, tc)])


def measure(n_target, dtype):
    scene, dr = scene_for(n_target, dtype)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=16)
    tgt = jnp.asarray(float(sim.state.dt) * 16 * 0.999, sim.state.dt.dtype)
    t0 = time.perf_counter()
    sim._chunk().lower(sim.state, sim.nbrs, sim.params, tgt).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.advance(float(tgt))  # first chunk: allocation, compile (again) and 16 steps
    first_chunk_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_before = sim.steps
    sim.advance(float(sim.state.time) + 48 * float(sim.state.dt) * 0.999)  # ~3 chunks
    run_s = time.perf_counter() - t0
    steps = sim.steps - n_before
    st, params, cfg = sim.state, sim.params, scene.config
    n = st.n
    h = float(params.h_over_dr) * dr
    m = float(params.rho0) * dr * dr
    eta = 0.1 * h
    spec = scene.spec

    upd = jax.jit(lambda nl, x: nb.update(spec, nl, x))
    rebuild = timeit(upd, sim.nbrs, st.position + 10 * dr)  # moved past the skin: rebuild
    check = timeit(upd, sim.nbrs, st.position)  # the usual step: displacement check only

    def density_visc(idx, x, u):
        p0 = ops.pairs(idx, x, h)
        rho = ops.summation_density(p0, m, h)
        rho = jnp.concatenate([rho, jnp.full((n - rho.shape[0],), float(params.rho0))])
        return ops.viscous_acceleration(p0, m, u, rho, params.mu, eta)

    nf = spec.fluid_rows or n  # the step runs the fluid-only terms on the fluid rows
    dens = timeit(jax.jit(density_visc), sim.nbrs.idx[:nf], st.position, st.velocity)

    def prune_rho(idx, x, act):
        i2, _ = nb.prune(idx, x, act, 2 * h, sim.pair_capacity)
        p = ops.pairs(i2, x, h)
        return i2, ops.summation_density(p, m, h)

    prune = timeit(jax.jit(prune_rho), sim.nbrs.idx, st.position, st.active)
    idx2, rho = jax.jit(prune_rho)(sim.nbrs.idx, st.position, st.active)

    def assemble(i2, x, rho_):
        p = ops.pairs(i2, x, h)
        return ops.laplacian_weights(p, m, rho_, eta)

    asm = timeit(jax.jit(assemble), idx2, st.position, rho)
    # the mat-vec, and the whole solve on the PPE the next step really solves (captured by an
    # injected solve), with Jacobi and with the two-level preconditioner (the default with this
    # operator from 3000 particles), and the latter's per-step setup: aggregation, coarse
    # matrix, Cholesky factor
    seen = {}

    def recording(sy, bb, x0):
        seen.update(system=sy, b=bb, x0=x0)
        return make_cg_solve(1e-2, 1)(sy, bb, x0)  # the step's result is not used

    # the step as the simulation builds it (with the static solid-solid pairs where the scene
    # has them), so the system captured is the operator the runs' CG really applies
    step = jisph.make_step(cfg, spec, sim.pair_capacity, solve=recording, solids=sim.solids)
    step((st, sim.nbrs, jnp.asarray(0, jnp.int32)), params, st.time + 1.0)
    real, rb, rx0 = seen["system"], seen["b"], seen["x0"]
    jacobi = dataclasses.replace(real, agg=None, n_agg=0)
    a = jacobi.a
    x = jnp.ones(n, a.dtype)
    mv = timeit(jax.jit(lambda sy, v: sy.matvec(v)), jacobi, x, reps=20)
    solve = jax.jit(make_cg_solve(cfg.cg_rtol, cfg.cg_maxiter))
    cg = timeit(solve, jacobi, rb, rx0)
    cg_its_jacobi = int(solve(jacobi, rb, rx0)[1].iterations)
    side, n_agg = coarse_layout(n, cfg.coarse_size, dr)  # for the report only
    _, _, n_used = coarse_aggregates(cfg, st, st.position)

    def coarse_setup(sy, xx):  # what the step adds with two-level: aggregates, A_c, Cholesky
        agg, n_agg_, _ = coarse_aggregates(cfg, st, xx)
        ac = dataclasses.replace(sy, agg=agg, n_agg=n_agg_).coarse_matrix()
        return jax.scipy.linalg.cho_factor(ac, lower=True)[0]

    setup = timeit(jax.jit(coarse_setup), jacobi, st.position)
    cg2 = timeit(solve, real, rb, rx0)
    cg_its_two_level = int(solve(real, rb, rx0)[1].iterations)

    def correct(i2, x, pr, rho_):
        p = ops.pairs(i2, x, h)
        return ops.pressure_gradient(p, m, pr, rho_)

    corr = timeit(jax.jit(correct), idx2[:nf], st.position, st.pressure, rho)

    # scipy CSR mat-vecs measured in the same run: of A, the reduced matrix CG solves
    # (A = S Eᵀ L E S + I − S², `PPESystem`), and of the unreduced Laplacian L of the same pair
    # tables; each against the JAX mat-vec applied LOOP times inside one compiled loop, as CG
    # applies it (and, for A, also as one jitted call, which adds a dispatch)
    a_csr, l_csr = csr_matrices(jacobi, np.dtype(cfg.dtype))
    xn = np.random.default_rng(0).normal(size=n)
    assert np.allclose(a_csr @ xn.astype(a_csr.dtype), np.asarray(jacobi.matvec(
        jnp.asarray(xn, a.dtype))), rtol=1e-4 if cfg.dtype == "float32" else 1e-10,
        atol=1e-3 if cfg.dtype == "float32" else 1e-8)
    loop = 50

    def laplacian(sy, v):  # L alone: the pair tables' row sums, no copy map, no surface weights
        return jnp.concatenate([row_laplacian(aa, ii, v, v[rows]) for rows, ii, aa in sy.blocks()]
                               + [jnp.zeros(n - sum(ii.shape[0] for _, ii, _ in sy.blocks()),
                                            v.dtype)])

    def in_loop(f):
        return jax.jit(lambda sy, v: lax.fori_loop(0, loop, lambda _, y: v + 1e-6 * f(sy, y), v))

    lap_in_loop, csr_l, lap_ratio = paired_times(in_loop(laplacian), (jacobi, x), loop, l_csr)
    mv_in_loop, csr_a, mv_ratio = paired_times(in_loop(lambda sy, y: sy.matvec(y)), (jacobi, x),
                                               loop, a_csr)

    hist = sim.history
    cg_its = float(np.mean(hist["cg_iterations"][-steps:])) if steps else float("nan")
    # rebuilds in the timed window (upper bound, see the module docstring)
    disp = np.asarray(hist["v_max"][-steps:]) * np.asarray(hist["dt"][-steps:])
    rebuilds, acc = 0, 0.0
    for d in disp:
        acc += d
        if acc > 0.5 * spec.skin:
            rebuilds, acc = rebuilds + 1, 0.0
    neighbour_share = (check + rebuild * rebuilds / max(steps, 1)) / (run_s / max(steps, 1))
    stages = dict(neighbour_check=check, neighbour_rebuild=rebuild, density_viscosity=dens,
                  prune_density_star=prune, ppe_assembly=asm, cg_matvec=mv,
                  cg_solve_jacobi=cg, coarse_setup=setup, cg_solve_two_level=cg2,
                  correction=corr)
    step_s = run_s / max(steps, 1)
    return dict(n_particles=n, n_fluid=scene.geometry.n_fluid, dr=dr, dtype=dtype,
                neighbour_slots=int(sim.nbrs.idx.shape[1]), pair_slots=int(sim.pair_capacity),
                compile_chunk16_s=compile_s, first_chunk16_s=first_chunk_s,
                steps_timed=steps, step_s=step_s, rebuilds_timed_upper=rebuilds,
                neighbour_share_upper=neighbour_share,
                particle_steps_per_s=n * steps / run_s, cg_iterations_mean=cg_its,
                cg_iterations_captured=dict(jacobi=cg_its_jacobi, two_level=cg_its_two_level),
                aggregates=dict(side_dr=side / dr, capacity=n_agg, used=int(n_used)),
                stages_s=stages,
                pair_tables=[list(ii.shape) for _, ii, _ in jacobi.blocks()],
                csr_nnz=dict(reduced=int(a_csr.nnz), laplacian=int(l_csr.nnz)),
                csr_reduced_matvec_s=csr_a, csr_laplacian_matvec_s=csr_l,
                matvec_in_loop_s=mv_in_loop, laplacian_matvec_in_loop_s=lap_in_loop,
                matvec_in_loop_over_csr=mv_ratio, matvec_call_over_csr=mv / csr_a,
                laplacian_in_loop_over_csr=lap_ratio,
                reallocations=len(sim.reallocations))


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    labels = [f"{r['n_particles'] // 1000}k {r['dtype'][-2:]}" for r in results]
    names = ["neighbour_check", "density_viscosity", "prune_density_star", "ppe_assembly",
             "coarse_setup", "correction"]
    bottom = np.zeros(len(results))
    for nm in names:
        v = np.array([r["stages_s"][nm] for r in results]) * 1e3
        ax.bar(labels, v, bottom=bottom, label=nm)
        bottom += v
    cg = np.array([r["cg_iterations_mean"] * r["stages_s"]["cg_matvec"] for r in results]) * 1e3
    ax.bar(labels, cg, bottom=bottom, label="CG (mean its x mat-vec)")
    ax.set_ylabel("ms per step")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 80000])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--name", default="step_costs",
                    help="results/NAME.json and NAME.png (a partial run keeps the full one)")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    results = []
    for n in args.sizes:
        for dt in args.dtypes:
            r = measure(n, dt)
            print(json.dumps({k: v for k, v in r.items() if k != "stages_s"}), flush=True)
            results.append(r)
    meta = dict(machine=platform.platform(), processor=platform.processor(),
                cpus=__import__("os").cpu_count(), jax=jax.__version__,
                date=time.strftime("%Y-%m-%d %H:%M"))
    (OUT / f"{args.name}.json").write_text(json.dumps(dict(meta=meta, results=results),
                                                       indent=2))
    plot(results, OUT / f"{args.name}.png")


if __name__ == "__main__":
    main()
