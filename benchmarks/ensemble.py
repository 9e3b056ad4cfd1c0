"""Ensemble throughput (issue 7): B members as one vmapped program against B sequential runs.

For B = 1, 4, 16 members (β spread over 0.90-0.98) of a column collapse, the same simulated
time window from t = 0 is run (a) as one `Ensemble` (jit of vmap of the scan chunk, one
compile) and (b) as B sequential `Simulation` runs sharing one compiled chunk, each from the
scene's initial state. Each program is run once untimed (compile), then `--reps` times timed
(`Ensemble.reset` / a reset Simulation between repetitions): the best wall time is kept, and the
median process CPU time, which the other jobs on a shared machine disturb less.
Reported: member-steps per second (wall and CPU), particle-steps per second, the ratios
ensemble/sequential, the compile time of each program, and the CG "lockstep" factor of the
ensemble (per step, the iterations of the slowest member over the mean: under vmap every member
waits for the slowest). ``--no-sync B`` (default B = 4) adds the ensemble with jax-md's own
per-list rebuild decision (under vmap: every list rebuilt at every step) to show what the
synchronised rebuild
saves. ``--sharded`` adds a run over 2 host devices (a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=2) for the largest B.

    python -m benchmarks.ensemble [--sizes small medium] [--members 1 4 16] [--steps 64 32]
                                  [--reps 3] [--no-sync 4] [--sharded]

Writes benchmarks/results/ensemble.json and ensemble.png. Absolute times on the shared 2-core
machine are noisy; compare ratios from one run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import time

import jax
import numpy as np

import jisph
from jisph._ensemble import Ensemble, params_grid

OUT = pathlib.Path(__file__).resolve().parent / "results"
CHUNK = 32


def make_scene(size: str, dtype="float64"):
    if size == "small":  # 482 particles (200 fluid)
        return jisph.column_collapse(a=0.05, dr=0.005, tank_length=0.2, dtype=dtype)
    if size == "medium":  # ~4.9k particles, the 5k scene of benchmarks/step_costs.py
        dr = math.sqrt(2.0 / (0.75 * 5000))
        return jisph.column_collapse(a=1.0, dr=dr, tank_length=4.0, dtype=dtype)
    raise ValueError(size)


def t_window(scene, steps):
    """A simulated time of about `steps` steps from t = 0 (dt shrinks as the column falls)."""
    return steps * float(scene.state.dt) * 0.999


def betas(b):
    return np.linspace(0.90, 0.98, b) if b > 1 else np.array([0.94])


def timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def summarise(mode, b, n, walls, cpus, member_steps, warm_s, **extra):
    wall, cpu = min(walls), float(np.median(cpus))
    return dict(mode=mode, members=b, wall_s_best=wall, wall_s_all=walls, cpu_s_median=cpu,
                warm_compile_s=warm_s, member_steps=member_steps,
                member_steps_per_s=member_steps / wall,
                particle_steps_per_s=n * member_steps / wall,
                member_steps_per_cpu_s=member_steps / cpu, **extra)


def run_ensemble(scene, b, steps, reps=3, sync=True, devices=None):
    t_end = t_window(scene, steps)
    ens = Ensemble(scene, params_grid(scene.params, beta=betas(b)), chunk_steps=CHUNK,
                   devices=devices or [jax.devices()[0]], sync_rebuild=sync)
    _, warm_s, _ = timed(lambda: ens.advance(t_end))  # compile + one pass, not timed
    walls, cpus = [], []
    for _ in range(reps):
        ens.reset()
        r, w, c = timed(lambda: jax.block_until_ready(ens.advance(t_end)))
        walls.append(w)
        cpus.append(c)
    member_steps = int(np.sum(r.steps()))
    its = [np.asarray(h["cg_iterations"]) for h in r.history]
    k = min(len(i) for i in its)
    its = np.stack([i[:k] for i in its])
    lockstep = float(np.mean(its.max(axis=0)) / np.mean(its))
    return summarise("ensemble" + ("" if sync else "_nosync"), b, scene.state.n, walls, cpus,
                     member_steps, warm_s, cg_lockstep_factor=lockstep,
                     cg_iterations_mean=float(np.mean(its)), trace_count=r.trace_count,
                     ok=bool(r.ok.all()), devices=r.devices,
                     member_devices=sorted(set(r.member_devices)))


def run_sequential(scene, b, steps, reps=3):
    t_end = t_window(scene, steps)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=CHUNK)
    nbrs0 = sim.nbrs
    params = [jisph.Params.create(beta=float(beta), u_ref=float(scene.params.u_ref),
                                  dtype=scene.config.jdtype) for beta in betas(b)]

    def one(p):
        sim.state, sim.nbrs = scene.state, nbrs0
        sim.history = {k: [] for k in sim.history}
        jax.block_until_ready(sim.advance(t_end, params=p).position)
        return sim.steps, float(np.mean(sim.history["cg_iterations"]))

    _, warm_s, _ = timed(lambda: one(params[0]))  # compile + one member, not timed
    walls, cpus = [], []
    for _ in range(reps):
        out, w, c = timed(lambda: [one(p) for p in params])
        walls.append(w)
        cpus.append(c)
    return summarise("sequential", b, scene.state.n, walls, cpus, int(sum(o[0] for o in out)),
                     warm_s, cg_iterations_mean=float(np.mean([o[1] for o in out])),
                     trace_count=sim.trace_count, reallocations=len(sim.reallocations))


CHILD = """
import json, sys
sys.path.insert(0, {root!r})
from benchmarks.ensemble import make_scene, run_ensemble
import jax
r = run_ensemble(make_scene({size!r}), {b}, {steps}, reps={reps}, devices=jax.devices())
print(json.dumps(r))
"""


def run_sharded(size, b, steps, reps):
    root = str(pathlib.Path(__file__).resolve().parents[1])
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", CHILD.format(root=root, size=size, b=b,
                                                             steps=steps, reps=reps)],
                         env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r["mode"] = "ensemble_2dev"
    return r


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["size"] for r in results}, key=lambda s: ["small", "medium"].index(s))
    fig, axes = plt.subplots(1, len(sizes), figsize=(5 * len(sizes), 3.8), squeeze=False)
    for ax, size in zip(axes[0], sizes):
        rs = [r for r in results if r["size"] == size]
        modes = [m for m in ("sequential", "ensemble", "ensemble_nosync", "ensemble_2dev")
                 if any(r["mode"] == m for r in rs)]
        bs = sorted({r["members"] for r in rs})
        w = 0.8 / len(modes)
        for k, m in enumerate(modes):
            v = [next((r["particle_steps_per_s"] for r in rs if r["mode"] == m
                       and r["members"] == b), 0.0) for b in bs]
            ax.bar(np.arange(len(bs)) + k * w, v, w, label=m)
        ax.set_xticks(np.arange(len(bs)) + 0.4 - w / 2, [f"B = {b}" for b in bs])
        ax.set_ylabel("particle-steps / s (all members, wall)")
        ax.set_title(f"{size}: {rs[0]['n_particles']} particles, {rs[0]['dtype']}")
        ax.set_ylim(0, 1.35 * max(r["particle_steps_per_s"] for r in rs))
        ax.legend(fontsize=7, ncol=2, loc="upper center")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["small", "medium"])
    ap.add_argument("--members", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--steps", type=int, nargs="+", default=[64, 32],
                    help="steps per timed window, one per size")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (best wall kept)")
    ap.add_argument("--no-sync", type=int, nargs="*", default=[4], metavar="B",
                    help="member counts also run without synced rebuilds (default: 4)")
    ap.add_argument("--sharded", action="store_true", help="also run on 2 host devices")
    ap.add_argument("--out", default=str(OUT / "ensemble.json"))
    ap.add_argument("--plot-only", action="store_true", help="redraw the PNG from --out")
    args = ap.parse_args()
    if args.plot_only:
        out = pathlib.Path(args.out)
        plot(json.loads(out.read_text())["results"], out.with_suffix(".png"))
        return
    OUT.mkdir(exist_ok=True)
    load0 = os.getloadavg()
    results = []
    steps_for = dict(zip(args.sizes, args.steps + args.steps[-1:] * len(args.sizes)))
    for size in args.sizes:
        scene = make_scene(size)
        steps = steps_for[size]
        base = dict(size=size, n_particles=scene.state.n, dtype=scene.config.dtype)
        for b in args.members:
            runs = [run_sequential(scene, b, steps, args.reps),
                    run_ensemble(scene, b, steps, args.reps)]
            if b in args.no_sync:
                runs.append(run_ensemble(scene, b, steps, args.reps, sync=False))
            if args.sharded and b == max(args.members):
                runs.append(run_sharded(size, b, steps, args.reps))
            seq = runs[0]["member_steps_per_s"]
            for r in runs:
                r.update(base)
                r["throughput_vs_sequential"] = r["member_steps_per_s"] / seq
                r["cpu_efficiency_vs_sequential"] = (r["member_steps_per_cpu_s"]
                                                     / runs[0]["member_steps_per_cpu_s"])
                print(json.dumps(r), flush=True)
                results.append(r)
    meta = dict(machine=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__,
                date=time.strftime("%Y-%m-%d %H:%M"), steps_window=steps_for, reps=args.reps,
                chunk_steps=CHUNK, load_average_start=load0, load_average_end=os.getloadavg(),
                note="one run; shared 2-core CPU; compare ratios within this file")
    out = pathlib.Path(args.out)
    out.write_text(json.dumps(dict(meta=meta, results=results), indent=2))
    plot(results, out.with_suffix(".png"))


if __name__ == "__main__":
    main()
