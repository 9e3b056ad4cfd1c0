"""Measurements behind docs/scaling.md: the PPE mat-vec and CG iteration per particle on this
CPU, and a slab-decomposed CG iteration (shard_map, halo exchange by ppermute, dot products by
psum) on 2 host devices, against the same iteration on one device; and the memory per particle
of a compiled chunk (XLA's buffer assignment, `compiled.memory_analysis()`).

The operator is `PPESystem` (the Brookshaw PPE of the default scenes) on a synthetic channel: a
square lattice nx × ny with the 20 neighbours inside 2h = 2.4 dr of each particle, 28 pair slots
per particle (the scenes' pair capacity), the top row on the free surface (s = 0). This is the
CG's own work without the neighbour search, so it can be built for 1M particles in seconds.

    python -m benchmarks.scaling_estimate [--sizes 250000 1000000] [--depth-rows 230]
    python -m benchmarks.scaling_estimate --only-memory

Writes benchmarks/results/scaling_estimate.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jisph  # noqa: F401  (enables float64)
from jisph._pressure import PPESystem, _pcg

from benchmarks._common import timings

OUT = pathlib.Path(__file__).resolve().parent / "results"
K2 = 28
HALO = 3  # columns within 2h = 2.4 dr of a cut
OFFSETS = [(dx, dy) for dx in range(-2, 3) for dy in range(-2, 3)
           if (dx, dy) != (0, 0) and dx * dx + dy * dy < 2.4**2]


def lattice_system(nx, ny, dtype, x_offset=0):
    """PPESystem of an nx × ny lattice (column-major: i = x·ny + y); padding = N."""
    n = nx * ny
    x, y = np.divmod(np.arange(n), ny)
    idx = np.full((n, K2), n, np.int32)
    a = np.zeros((n, K2))
    for k, (dx, dy) in enumerate(OFFSETS):
        xx, yy = x + dx, y + dy
        ok = (xx >= 0) & (xx < nx) & (yy >= 0) & (yy < ny)
        idx[ok, k] = (xx * ny + yy)[ok]
        # symmetric smooth weights (a_ij = a_ji): a function of the pair's distance and of the
        # pair's global position, so that slabs reproduce the global operator exactly
        r2 = dx * dx + dy * dy
        gx = x_offset + x + 0.5 * dx
        a[ok, k] = (1.0 / r2 * (1.0 + 0.1 * np.sin(0.01 * gx) * np.cos(0.02 * (y + 0.5 * dy))))[ok]
    s = np.where(y == ny - 1, 0.0, 1.0)
    return PPESystem(jnp.asarray(idx), jnp.asarray(a, dtype), jnp.asarray(s, dtype),
                     jnp.arange(n, dtype=jnp.int32))


def best(fn, *args, reps=7):
    """(best, median) seconds per call."""
    return timings(fn, *args, reps=reps)


ITERS = 40


def cg_iterations(system, b):
    """ITERS PCG iterations (rtol = 0: never stops early)."""
    dinv = 1.0 / system.diagonal()
    x, _ = _pcg(system.matvec, b, jnp.zeros_like(b), dinv, 0.0, ITERS)
    return x


def single_device(n, ny, dtype):
    nx = n // ny
    sys_ = lattice_system(nx, ny, dtype)
    v = jnp.asarray(np.random.default_rng(0).normal(size=nx * ny), dtype) * sys_.s
    mv_best, mv_med = best(jax.jit(lambda s, x: s.matvec(x)), sys_, v)
    cg_best, cg_med = best(jax.jit(cg_iterations), sys_, v, reps=3)
    return dict(n_particles=nx * ny, nx=nx, ny=ny, dtype=dtype, matvec_s=mv_best,
                matvec_s_median=mv_med, matvec_ns_per_particle=1e9 * mv_best / (nx * ny),
                cg_iteration_s=cg_best / ITERS, cg_iteration_s_median=cg_med / ITERS,
                cg_iteration_ns_per_particle=1e9 * cg_best / ITERS / (nx * ny),
                bytes_per_particle_matvec=int(K2 * (4 + np.dtype(dtype).itemsize)
                                              + 4 * np.dtype(dtype).itemsize))


CHILD = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, {root!r})
import jax, jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from benchmarks.scaling_estimate import lattice_system, best, HALO, ITERS
import jisph
from jisph._pressure import PPESystem

n, ny, dtype, comm = {n}, {ny}, {dtype!r}, {comm}
nd = len(jax.devices())
nx = (n // ny) // nd * nd
w = nx // nd  # owned columns per slab
glob = lattice_system(nx, ny, dtype)
rng = np.random.default_rng(0)
v = jnp.asarray(rng.normal(size=nx * ny), dtype) * glob.s

# per slab: the local lattice of w + 2·HALO columns (halo columns on both sides; the outer
# slabs' outer halo is padding outside the channel: weights there are zeroed)
slabs = []
for d in range(nd):
    x0 = d * w - HALO
    loc = lattice_system(w + 2 * HALO, ny, dtype, x_offset=x0)
    xs = np.repeat(np.arange(x0, x0 + w + 2 * HALO), ny)
    inside = (xs >= 0) & (xs < nx)
    nloc = (w + 2 * HALO) * ny
    jx = np.where(np.asarray(loc.idx) < nloc, xs[np.minimum(np.asarray(loc.idx), nloc - 1)], -1)
    a = np.where(inside[:, None] & (jx >= 0) & (jx < nx), np.asarray(loc.a), 0.0)
    slabs.append((np.asarray(loc.idx), a, np.asarray(loc.s)))
mesh = Mesh(np.asarray(jax.devices()), ("x",))
sh = NamedSharding(mesh, P("x"))
idx = jax.device_put(np.stack([s[0] for s in slabs]), sh)
a = jax.device_put(np.stack([s[1] for s in slabs]).astype(dtype), sh)
s_ = jax.device_put(np.stack([s[2] for s in slabs]).astype(dtype), sh)
vo = jax.device_put(np.asarray(v).reshape(nd, w * ny), sh)
hb = HALO * ny
right = [(i, (i + 1) % nd) for i in range(nd)]
left = [(i, (i - 1) % nd) for i in range(nd)]

def local_matvec(idx, a, s, xo):
    idx, a, s, xo = idx[0], a[0], s[0], xo[0]
    if comm:
        from_left = jax.lax.ppermute(xo[-hb:], "x", right)   # my left halo
        from_right = jax.lax.ppermute(xo[:hb], "x", left)    # my right halo
    else:
        from_left, from_right = xo[-hb:], xo[:hb]
    xe = jnp.concatenate([from_left, xo, from_right])
    y = PPESystem(idx, a, s, jnp.arange(xe.shape[0], dtype=jnp.int32)).matvec(xe)
    return y[hb:-hb][None]

def dot(u, v):
    d = jnp.sum(u * v)
    return jax.lax.psum(d, "x") if comm else d

def cg(idx, a, s, b):
    # the same PCG recursion as jisph._pressure._pcg, with local mat-vec + global dots
    mv = lambda p: local_matvec(idx, a, s, p)
    dinv = 1.0 / jnp.maximum(jnp.sum(a[0], axis=1)[hb:-hb], 1e-30)[None]
    x = jnp.zeros_like(b); r = b; z = dinv * r; p = z; rz = dot(r, z)
    def body(k, st):
        x, r, p, rz = st
        ap = mv(p)
        alpha = rz / dot(p, ap)
        x = x + alpha * p; r = r - alpha * ap; z = dinv * r
        rzn = dot(r, z)
        return x, r, z + (rzn / rz) * p, rzn
    x, r, p, rz = jax.lax.fori_loop(0, ITERS, body, (x, r, p, rz))
    return x

spec = P("x")
mv = jax.jit(jax.shard_map(local_matvec, mesh=mesh, in_specs=spec, out_specs=spec,
                           check_vma=False))
cgf = jax.jit(jax.shard_map(cg, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))
out = dict(devices=nd, comm=comm, n_particles=nx * ny, halo_particles_per_cut_side=hb)
if comm:
    y = np.asarray(mv(idx, a, s_, vo)).reshape(-1)
    ref = np.asarray(jax.jit(lambda q, x: q.matvec(x))(glob, v))
    out["max_abs_diff_vs_global_matvec"] = float(np.max(np.abs(y - ref)))
    out["ref_scale"] = float(np.max(np.abs(ref)))
out["matvec_s"], out["matvec_s_median"] = best(mv, idx, a, s_, vo)
t_best, t_med = best(cgf, idx, a, s_, vo, reps=3)
out["cg_iteration_s"], out["cg_iteration_s_median"] = t_best / ITERS, t_med / ITERS
print(json.dumps(out))
"""


def decomposed(n, ny, dtype, devices, comm):
    root = str(pathlib.Path(__file__).resolve().parents[1])
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
               JAX_PLATFORMS="cpu")
    code = CHILD.format(root=root, n=n, ny=ny, dtype=dtype, comm=comm)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       check=False)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-3000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def memory_per_particle(cases=((20_000, "float32"), (80_000, "float32"), (80_000, "float64"))):
    """Bytes per particle of a compiled 16-step chunk (XLA buffer assignment on this backend:
    temporaries + arguments + outputs), for column collapses of the given sizes."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    import gpu_check as g

    out = []
    for n, dt in cases:
        sc = g.scene_for(n, dt)
        from jisph import Simulation
        sim = Simulation.from_scene(sc, chunk_steps=16, pair_capacity=g.PAIR_CAPACITY)
        tgt = jnp.asarray(1.0, sc.config.jdtype)
        m = sim._chunk().lower(sim.state, sim.nbrs, sim.params, tgt).compile().memory_analysis()
        total = m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes
        r = dict(n_particles=sc.state.n, dtype=dt, temp_bytes=m.temp_size_in_bytes,
                 argument_bytes=m.argument_size_in_bytes, output_bytes=m.output_size_in_bytes,
                 neighbour_slots=int(sim.nbrs.idx.shape[1]),
                 cell_capacity=int(sim.nbrs.cell_list_capacity),
                 bytes_per_particle=total / sc.state.n)
        print(json.dumps(r), flush=True)
        out.append(r)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[250_000, 1_000_000])
    ap.add_argument("--depth-rows", type=int, default=230,
                    help="rows across the depth (0.25 m at dr = 1.08 mm: a 1M-particle reach)")
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    ap.add_argument("--decomposed-size", type=int, default=1_000_000)
    ap.add_argument("--only-memory", action="store_true",
                    help="only (re)measure the memory per particle, merged into the JSON")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    path = OUT / "scaling_estimate.json"
    if args.only_memory:
        data = json.loads(path.read_text()) if path.exists() else {}
        data["memory_per_particle"] = memory_per_particle()
        path.write_text(json.dumps(data, indent=2))
        return
    single = []
    for n in args.sizes:
        for dt in args.dtypes:
            r = single_device(n, args.depth_rows, dt)
            print(json.dumps(r), flush=True)
            single.append(r)
    dec = []
    for dt in args.dtypes:
        for comm in (False, True):
            r = decomposed(args.decomposed_size, args.depth_rows, dt, 2, comm)
            r["dtype"] = dt
            print(json.dumps(r), flush=True)
            dec.append(r)
    meta = dict(machine=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__,
                date=time.strftime("%Y-%m-%d %H:%M"), load_average=os.getloadavg(),
                cg_iterations_timed=ITERS, pair_slots=K2, halo_columns=HALO,
                note="2 host devices share the same 2 cores: the decomposed timings measure the "
                     "overhead of ppermute/psum on host devices, not a speed-up")
    mem = memory_per_particle()
    path.write_text(json.dumps(dict(meta=meta, single_device=single,
                                    decomposed_2_host_devices=dec, memory_per_particle=mem),
                               indent=2))


if __name__ == "__main__":
    main()
