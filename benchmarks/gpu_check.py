"""A short, prepared check of jisph on one GPU (issue 7), for whoever gets a GPU machine.

Self-contained (jisph + jax only, no network), time-boxed, and writes what it measured after
every phase, so a run cut short still leaves its results:

  1. environment: devices, versions, memory;
  2. ~100k particles, float32: compile time, particle-steps per second, CG iterations; one
     chunk re-run under ``jax.transfer_guard("disallow")`` (no implicit host transfer inside
     the time loop) and the lowered chunk searched for host callbacks; dtypes of the state;
  3. ~1M particles, float32: the same;
  4. the largest scene that fits (float32, one step with a short CG each): first the size
     predicted from the peak memory per particle at 1M, then ×1.3 / ×0.7 / bisection until
     bracketed to 35 %, out of time (60 % of the budget) or five tries;
  5. ensembles on the device: 1, 16, 64 members of a ~5k-particle scene (the `simulate_batch`
     path, vmap of the chunk), in member-steps per second against one member;
  6. ~100k and ~1M particles in float64, if time is left.

Scenes are column collapses (a 1 m × 2 m column in a 4 m tank) with dr chosen for the target
particle count; the CG limit is raised to 5000 iterations for the timed phases so iteration
counts are measured rather than capped.

    python benchmarks/gpu_check.py                 # on the GPU machine: at most ~8 minutes
    python benchmarks/gpu_check.py --tiny          # end-to-end check on a CPU (~2-4 min)
    python benchmarks/gpu_check.py --budget 300    # seconds for all phases (default 450)
    python benchmarks/gpu_check.py --phases largest ensemble   # a subset, e.g. for a rerun

Each phase starts only if its estimated time fits in what is left of the budget; a phase that
runs over is not interrupted, so keep the command's own timeout ~2 minutes above the budget.

Results: $OUT/gpu_check.json when $OUT is set, else ./gpu_check_results/gpu_check.json.
"""

from __future__ import annotations

import os

# use most of the GPU memory (jax preallocates 75 % by default); set before jax is imported
os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.92")

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402

T0 = time.perf_counter()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import jisph  # noqa: E402
from jisph._ensemble import Ensemble, params_grid  # noqa: E402

PHASES = ("medium32", "large32", "largest", "ensemble", "medium64", "large64")
PAIR_CAPACITY = 28  # ceil(20 · 1.3) + 2: a lattice at h = 1.2 dr has 20 neighbours inside 2h


def out_path() -> pathlib.Path:
    root = pathlib.Path(os.environ["OUT"]) if os.environ.get("OUT") else pathlib.Path(
        "gpu_check_results")
    root.mkdir(parents=True, exist_ok=True)
    return root / "gpu_check.json"


REPORT: dict = {"phases": {}, "errors": []}


def save():
    REPORT["elapsed_s"] = time.perf_counter() - T0
    out_path().write_text(json.dumps(REPORT, indent=2, default=str))


def elapsed():
    return time.perf_counter() - T0


def dr_for(n_target: int) -> float:
    """dr with n_fluid + n_solid ≈ n_target: 2/dr² fluid, ~3 layers × 8.8 m of walls / dr."""
    return 4.0 / (-26.4 + math.sqrt(26.4**2 + 8.0 * n_target))


def scene_for(n_target, dtype, cg_maxiter=5000):
    return jisph.column_collapse(a=1.0, dr=dr_for(n_target), tank_length=4.0, dtype=dtype,
                                 cg_maxiter=cg_maxiter, cg_rtol=1e-6 if dtype == "float64"
                                 else 1e-5)


def memory():
    try:
        s = jax.devices()[0].memory_stats() or {}
        return {k: s[k] for k in ("bytes_in_use", "peak_bytes_in_use", "bytes_limit") if k in s}
    except Exception:  # CPU backends may not report
        return {}


def is_oom(e: BaseException) -> bool:
    m = str(e)
    return "RESOURCE_EXHAUSTED" in m or "out of memory" in m.lower() or "OOM" in m


def host_callbacks(sim, tgt) -> list:
    """Host callback custom-calls in the lowered chunk (should be none)."""
    text = sim._chunk().lower(sim.state, sim.nbrs, sim.params, tgt).as_text()
    sim.trace_count -= 1  # lowering traced once more; do not count it as a run retrace
    hits = [w for w in ("callback", "host_compute", "xla_python") if w in text]
    return hits


def timed_run(n_target, dtype, steps, chunk, checks=False):
    """Build, compile (first chunk), then time `steps` steps; CG iterations of those steps."""
    t = time.perf_counter()
    scene = scene_for(n_target, dtype)
    build_s = time.perf_counter() - t
    t = time.perf_counter()
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=chunk, pair_capacity=PAIR_CAPACITY)
    alloc_s = time.perf_counter() - t
    dt0 = float(scene.state.dt)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t = time.perf_counter()
        sim.advance(chunk * dt0 * 0.999)  # compile + first chunk
        first_s = time.perf_counter() - t
        s0, h0 = sim.steps, len(sim.history["dt"])
        t = time.perf_counter()
        state = sim.advance(float(sim.state.time) + steps * dt0 * 0.999)
        jax.block_until_ready(state.position)
        run_s = time.perf_counter() - t
    taken = sim.steps - s0
    its = np.asarray(sim.history["cg_iterations"][h0:])
    r = dict(n_particles=scene.state.n, n_fluid=scene.geometry.n_fluid, dr=scene.config.dr,
             dtype=dtype, build_s=build_s, allocate_s=alloc_s, compile_plus_first_chunk_s=first_s,
             steps_timed=taken, run_s=run_s, step_s=run_s / max(taken, 1),
             particle_steps_per_s=scene.state.n * taken / run_s,
             cg_iterations_mean=float(its.mean()) if len(its) else None,
             cg_iterations_max=int(its.max()) if len(its) else None,
             cg_maxiter=scene.config.cg_maxiter, cg_rtol=scene.config.cg_rtol,
             cg_failures=sim.cg_failures, reallocations=sim.reallocations,
             neighbour_slots=int(sim.nbrs.idx.shape[1]), pair_slots=int(sim.pair_capacity),
             trace_count=sim.trace_count, memory=memory(),
             warnings=sorted({type(w.message).__name__ for w in caught}))
    leaves = {f: str(getattr(state, f).dtype) for f in ("position", "velocity", "pressure",
                                                        "density", "time", "dt")}
    r["state_dtypes"] = leaves
    r["dtype_ok"] = all(v == dtype for v in leaves.values())
    if checks:
        tgt = jnp.asarray(float(sim.state.time) + chunk * dt0, scene.config.jdtype)
        try:
            with jax.transfer_guard("disallow"):
                out = sim._chunk()(sim.state, sim.nbrs, sim.params, tgt)
                jax.block_until_ready(out[0].position)
            r["transfer_guard_disallow_ok"] = True
        except Exception as e:  # noqa: BLE001
            r["transfer_guard_disallow_ok"] = False
            r["transfer_guard_error"] = str(e)[:500]
        try:
            r["host_callbacks_in_chunk"] = host_callbacks(sim, tgt)
        except Exception as e:  # noqa: BLE001
            r["host_callbacks_in_chunk"] = f"lowering failed: {e}"[:300]
    del sim, scene, state
    gc.collect()
    return r


def ensemble_run(n_target, members, steps, dtype="float32"):
    scene = scene_for(n_target, dtype, cg_maxiter=1000)
    t_end = steps * float(scene.state.dt) * 0.999
    pb = params_grid(scene.params, beta=np.linspace(0.90, 0.98, members) if members > 1
                     else [0.94])
    ens = Ensemble(scene, pb, chunk_steps=16, pair_capacity=PAIR_CAPACITY)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t = time.perf_counter()
        ens.advance(t_end)
        first_s = time.perf_counter() - t
        ens.reset()
        t = time.perf_counter()
        r = ens.advance(t_end)
        jax.block_until_ready(r.states.position)
        run_s = time.perf_counter() - t
    ms = int(np.sum(r.steps()))
    return dict(members=members, n_particles=scene.state.n, dtype=dtype,
                compile_plus_first_s=first_s, run_s=run_s, member_steps=ms,
                member_steps_per_s=ms / run_s,
                particle_steps_per_s=scene.state.n * ms / run_s, ok=bool(r.ok.all()),
                cg_failures=int(r.cg_failures.sum()), trace_count=r.trace_count,
                devices=r.devices, warnings=sorted({type(w.message).__name__ for w in caught}))


def fits(n_target, dtype="float32"):
    """One step of an n-particle scene with a short CG: does it fit in memory?"""
    t = time.perf_counter()
    scene = scene_for(n_target, dtype, cg_maxiter=20)
    build_s = time.perf_counter() - t
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=1, pair_capacity=PAIR_CAPACITY)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim.advance(0.999 * float(scene.state.dt))
    jax.block_until_ready(sim.state.position)
    r = dict(n_particles=scene.state.n, dtype=dtype, build_s=build_s,
             total_s=time.perf_counter() - t, memory=memory())
    del sim, scene
    gc.collect()
    return r


def phase(name, fn, need_s, budget):
    """Run fn() if the estimated need fits in what is left of the budget; record the result."""
    left = budget - elapsed()
    if left < need_s:
        REPORT["phases"][name] = dict(skipped=f"needs ~{need_s:.0f} s, {left:.0f} s left")
        print(f"[{elapsed():6.1f}s] skip {name}: needs ~{need_s:.0f} s, {left:.0f} s left",
              flush=True)
        save()
        return None
    print(f"[{elapsed():6.1f}s] {name} ...", flush=True)
    t = time.perf_counter()
    try:
        res = fn()
    except Exception as e:  # noqa: BLE001
        res = dict(error=str(e)[:2000], oom=is_oom(e))
        REPORT["errors"].append(dict(phase=name, trace=traceback.format_exc()[-3000:]))
        jax.clear_caches()
        gc.collect()
    if isinstance(res, dict):
        res["phase_s"] = time.perf_counter() - t
    REPORT["phases"][name] = res
    print(f"[{elapsed():6.1f}s] {name}: {json.dumps(res, default=str)[:600]}", flush=True)
    save()
    return res


def largest(start, stop_at_s, bytes_per_particle=None, limit=None, dtype="float32"):
    """Find the largest scene whose step fits in memory, before `stop_at_s` (elapsed).

    With the bytes per particle measured at 1M particles, the first try is the predicted
    maximum (85 % of the memory limit), then ×1.3 after a fit or ×0.7 after an out-of-memory
    error; without a prediction (a CPU) the count doubles from `start` until a try fails.
    """
    tries, last_s = [], None
    if bytes_per_particle and limit:
        n = int(0.85 * limit / bytes_per_particle)
        grow, shrink = 1.3, 0.7
    else:
        n, grow, shrink = start, 2.0, None
    lo, hi = None, None  # largest fitting / smallest failing so far
    for _ in range(5):
        left = stop_at_s - elapsed()
        # build, allocation and compile grow with N: the next try costs more than the last
        need = 1.5 * last_s * max(1.0, n / lo) + 10 if (last_s and lo) else 60
        if left < need:
            tries.append(dict(n_target=n, skipped=f"needs ~{need:.0f} s, {left:.0f} s left"))
            break
        try:
            r = fits(n, dtype)
            r.update(n_target=n, fits=True)
            tries.append(r)
            last_s = r["total_s"]
            lo = n
            print(f"[{elapsed():6.1f}s]   {n} fits ({r['n_particles']} particles, "
                  f"{r['total_s']:.1f} s)", flush=True)
        except Exception as e:  # noqa: BLE001
            oom = is_oom(e)
            tries.append(dict(n_target=n, fits=False, oom=oom, error=str(e)[:800]))
            print(f"[{elapsed():6.1f}s]   {n}: {'OOM' if oom else 'error'}", flush=True)
            jax.clear_caches()
            gc.collect()
            if not oom:
                break
            hi = n
        REPORT["phases"]["largest_float32_partial"] = tries
        save()
        if hi is not None and lo is not None and hi / lo < 1.35:
            break
        if hi is None:
            n = int(n * grow)
        elif lo is None:
            if shrink is None:
                break
            n = int(n * shrink)
        else:
            n = int(math.sqrt(lo * hi))
    ok = [t for t in tries if t.get("fits")]
    return dict(largest_fitting=max((t["n_particles"] for t in ok), default=None),
                smallest_failing=min((t["n_target"] for t in tries if t.get("oom")),
                                     default=None),
                predicted_from_bytes_per_particle=bytes_per_particle, memory_limit=limit,
                tries=tries)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiny", action="store_true", help="small sizes: a CPU end-to-end check")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds for all phases (default 450, tiny 240)")
    ap.add_argument("--phases", nargs="+", default=list(PHASES), choices=list(PHASES),
                    help="phases to run (default: all, in this order)")
    args = ap.parse_args()
    budget = args.budget or (240.0 if args.tiny else 450.0)
    if args.tiny:
        sizes = dict(medium=2_000, large=8_000, ens=1_000, largest_from=16_000)
        steps = dict(medium=16, large=8, ens=16)
        members = [1, 4, 16]
    else:
        sizes = dict(medium=100_000, large=1_000_000, ens=5_000, largest_from=2_000_000)
        steps = dict(medium=32, large=8, ens=32)
        members = [1, 16, 64]
    REPORT["meta"] = dict(
        tiny=args.tiny, budget_s=budget, sizes=sizes, steps=steps, argv=sys.argv,
        devices=[str(d) for d in jax.devices()], backend=jax.default_backend(),
        device_kind=jax.devices()[0].device_kind, jax=jax.__version__,
        jaxlib=getattr(__import__("jaxlib"), "__version__", "?"), python=platform.python_version(),
        machine=platform.platform(), mem_fraction=os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"),
        memory=memory(), import_s=elapsed(), date=time.strftime("%Y-%m-%d %H:%M:%S"))
    print(json.dumps(REPORT["meta"]), flush=True)
    save()

    want = set(args.phases)
    med = big = None
    if "medium32" in want:
        med = phase("medium_float32", lambda: timed_run(sizes["medium"], "float32",
                                                         steps["medium"], 16, checks=True),
                    30, budget)
    est = (med or {}).get("phase_s", 60)
    if "large32" in want:
        big = phase("large_float32", lambda: timed_run(sizes["large"], "float32",
                                                       steps["large"], 8),
                    min(3 * est, 120), budget)
    if "largest" in want:
        bpp = limit = None
        mem = (big or {}).get("memory") or {}
        if mem.get("peak_bytes_in_use") and mem.get("bytes_limit"):
            bpp = mem["peak_bytes_in_use"] / big["n_particles"]
            limit = mem["bytes_limit"]
        phase("largest_float32", lambda: largest(sizes["largest_from"], budget * 0.6, bpp,
                                                 limit), 60, budget)
    ens = {}

    def ensembles():
        for b in members:
            if ens and budget - elapsed() < 3 * max(r["phase_s"] for r in ens.values()) + 10:
                ens[b] = dict(members=b, skipped="out of time")
                break
            t = time.perf_counter()
            ens[b] = ensemble_run(sizes["ens"], b, steps["ens"])
            ens[b]["phase_s"] = time.perf_counter() - t
            print(f"[{elapsed():6.1f}s]   ensemble B = {b}: {ens[b]['member_steps_per_s']:.1f} "
                  "member-steps/s", flush=True)
            REPORT["phases"]["ensemble_float32_partial"] = ens
            save()
        done = [r for r in ens.values() if "member_steps_per_s" in r]
        one = done[0]["member_steps_per_s"]
        return dict(runs=list(ens.values()),
                    member_throughput_vs_one_member={r["members"]: r["member_steps_per_s"] / one
                                                     for r in done})

    if "ensemble" in want:
        phase("ensemble_float32", ensembles, 60, budget)
    if "medium64" in want:
        phase("medium_float64", lambda: timed_run(sizes["medium"], "float64", steps["medium"],
                                                  16), est * 1.5, budget)
    if "large64" in want:
        phase("large_float64", lambda: timed_run(sizes["large"], "float64", steps["large"], 8),
              1.5 * (big or {}).get("phase_s", 120), budget)
    REPORT["done"] = True
    save()
    print(f"[{elapsed():6.1f}s] wrote {out_path()}", flush=True)


if __name__ == "__main__":
    main()
