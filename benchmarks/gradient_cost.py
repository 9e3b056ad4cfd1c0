"""Forward and gradient cost of a differentiable rollout (issue 4 benchmark).

A dam break of about 5k particles (a 1 m × 2 m column in a 6 m tank, the scene of
`step_costs.py` with a longer tank; fixed dt = cfl·dr/(4 u_ref), so 4000 steps are 0.52 s and
the front stays clear of the end wall),
levels at 40 stations at the end, loss = mean squared level, gradient with respect to (β, μ).
For each checkpointing policy ("none", "step", "sqrt", and "sqrt" without the inner per-step
checkpoint) and each number of steps:

* compile time and XLA's static memory analysis of the compiled program (temp + argument +
  output bytes: the peak of the buffer assignment), for every configuration, run or not;
* where run: wall time of one call after compilation, and the process's peak resident memory
  (ru_maxrss, each configuration in its own subprocess; the RSS after building the scene is
  reported as the baseline).

Configurations that cannot run here are compiled only (their memory figure is still exact)
and their time is extrapolated linearly in the number of steps from the largest run of the
same policy; the JSON says which numbers are measured and which are extrapolated.

    python -m benchmarks.gradient_cost [--particles 5000] [--steps 1000 4000] [--run-big step]
    python -m benchmarks.gradient_cost --case spheric_test5 --dr 0.0095 --dt 4.8e-4 ...

Writes benchmarks/results/gradient_cost.json and gradient_cost.png (with --case:
gradient_cost_CASE.json, .png; the case's own scene at that dr, 40 stations across its channel,
the fixed step given, as `benchmarks/calibrate_spheric.py` runs it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import resource
import subprocess
import sys
import time

OUT = pathlib.Path(__file__).resolve().parent / "results"
N_STATIONS = 40


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(cfg):
    """One configuration in this process; returns a dict (printed as JSON by the CLI)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jisph
    from jisph import _calibrate as C

    if cfg.get("case"):  # a case at the calibration's size, its fixed step given
        dr, dt = float(cfg["dr"]), float(cfg["dt"])
        case = jisph.load_case(cfg["case"], **{"resolution.dr": dr})
        scene = case.build()
        g = case["geometry"]
        x = np.linspace(g["x_start"] + dr, g["x_end"] - dr, N_STATIONS)
    else:
        n_fluid = 0.75 * cfg["particles"]
        dr = math.sqrt(2.0 / n_fluid)
        scene = jisph.column_collapse(a=1.0, dr=dr, tank_length=6.0)
        # a quarter of cfl·dr/u_ref: 4000 steps are 0.52 s, the front stays clear of the end
        # wall (with half of it, 1.04 s, the front reached the wall and one gradient run of
        # 4000 steps stopped with STEP_TOO_LARGE)
        dt = float(scene.params.cfl) * dr / (4.0 * float(scene.params.u_ref))
        x = np.linspace(0.05, 5.95, N_STATIONS)
    p = scene.params
    steps = int(cfg["steps"])
    policy = cfg["policy"]
    inner = policy != "sqrt-outer"
    ro = C.Rollout(scene, np.full(N_STATIONS, steps * dt), x,
                   checkpoint="sqrt" if policy.startswith("sqrt") else policy,
                   dt_max=dt * (1 + 1e-9), inner_checkpoint=inner)
    assert ro.n_steps == steps, (ro.n_steps, steps)
    rss0 = _rss_mb()

    if cfg["mode"] == "forward":
        def fn(beta, mu, st, nb):
            lv, info = ro.levels(p.replace(beta=beta, mu=mu), st, nb)
            return jnp.mean(lv**2), info.code
    else:
        def loss(beta, mu, st, nb):
            lv, info = ro.levels(p.replace(beta=beta, mu=mu), st, nb)
            return jnp.mean(lv**2), info.code

        fn = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)
    args = (p.beta, p.mu, ro.state, ro.nbrs)
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    out = dict(cfg, n_particles=int(scene.state.n),
               n_fluid=int(np.sum(np.asarray(scene.state.kind) == 0)), dr=dr, dt=dt,
               neighbour_slots=int(ro.nbrs.idx.shape[1]), pair_slots=int(ro.pair_capacity),
               segment_length=ro.segment_length if policy.startswith("sqrt") else None,
               compile_s=compile_s, temp_mb=ma.temp_size_in_bytes / 1e6,
               argument_mb=ma.argument_size_in_bytes / 1e6,
               output_mb=ma.output_size_in_bytes / 1e6,
               xla_peak_mb=(ma.temp_size_in_bytes + ma.argument_size_in_bytes
                            + ma.output_size_in_bytes) / 1e6,
               rss_baseline_mb=rss0)
    if cfg["run"]:
        t0 = time.perf_counter()
        res = jax.block_until_ready(compiled(*args))
        out["wall_s"] = time.perf_counter() - t0
        code = int(res[1] if cfg["mode"] == "forward" else res[0][1])
        out["code"] = code
        out["rss_peak_mb"] = _rss_mb()
        if cfg["mode"] == "gradient":
            out["grad"] = [float(g) for g in res[1]]
    return out


def _run_sub(cfg, timeout):
    cmd = [sys.executable, "-m", "benchmarks.gradient_cost", "--worker", json.dumps(cfg)]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                           cwd=pathlib.Path(__file__).resolve().parent.parent)
    except subprocess.TimeoutExpired:
        return dict(cfg, error=f"timed out after {timeout} s")
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        return dict(cfg, error=(r.stderr or r.stdout)[-2000:], returncode=r.returncode)
    out = json.loads(lines[-1])
    out["process_s"] = time.perf_counter() - t0
    return out


def plan(steps, run_big, particles, small_none, case=None):
    cfgs = []
    big = max(steps)
    for n in steps:
        cfgs.append(dict(mode="forward", policy="none", steps=n, run=True))
    for pol in ("step", "sqrt"):
        for n in steps:
            cfgs.append(dict(mode="gradient", policy=pol, steps=n, run=pol in run_big or n < big))
    for n in steps:
        cfgs.append(dict(mode="gradient", policy="sqrt-outer", steps=n, run=False))
        cfgs.append(dict(mode="gradient", policy="none", steps=n, run=False))
    # "none" stores every step's residuals: run it only where that fits, to time it
    for n in small_none:
        cfgs.append(dict(mode="gradient", policy="none", steps=n, run=True))
        cfgs.append(dict(mode="forward", policy="none", steps=n, run=True))
        cfgs.append(dict(mode="gradient", policy="step", steps=n, run=True))
        cfgs.append(dict(mode="gradient", policy="sqrt", steps=n, run=True))
    for c in cfgs:
        c["particles"] = particles
        c.update(case or {})
    return cfgs


def summarise(results):
    """Per (mode, policy): time per step from the largest run; extrapolated times."""
    rows = []
    runs = {}
    for r in results:
        if "wall_s" in r and r.get("code", 1) == 0:
            key = (r["mode"], r["policy"])
            if key not in runs or r["steps"] > runs[key]["steps"]:
                runs[key] = r
    for r in results:
        if "error" in r:
            rows.append(dict(r))
            continue
        row = {k: r[k] for k in ("mode", "policy", "steps", "compile_s", "xla_peak_mb",
                                 "temp_mb") if k in r}
        if "wall_s" in r:
            row.update(wall_s=r["wall_s"], time="measured" if r["code"] == 0 else
                       f"invalid run (code {r['code']})", rss_peak_mb=r["rss_peak_mb"],
                       rss_baseline_mb=r["rss_baseline_mb"], code=r["code"])
        elif (r["mode"], r["policy"]) in runs:
            ref = runs[(r["mode"], r["policy"])]
            row.update(wall_s=ref["wall_s"] * r["steps"] / ref["steps"],
                       time=f"extrapolated from {ref['steps']} steps")
        else:
            row.update(wall_s=None, time="not run")
        rows.append(row)
    def valid(r):
        return r.get("wall_s") and not r.get("time", "").startswith("invalid")

    fwd = {r["steps"]: r for r in rows if r.get("mode") == "forward" and valid(r)}
    for r in rows:
        if r.get("mode") == "gradient" and valid(r) and r["steps"] in fwd:
            r["gradient_over_forward"] = r["wall_s"] / fwd[r["steps"]]["wall_s"]
    return rows


def plot(rows, path, what="~5k particles"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    styles = {("forward", "none"): ("k", "forward"),
              ("gradient", "none"): ("tab:gray", "grad none"),
              ("gradient", "step"): ("tab:blue", "grad step"),
              ("gradient", "sqrt"): ("tab:red", "grad sqrt"),
              ("gradient", "sqrt-outer"): ("tab:orange", "grad sqrt (segments only)")}
    for key, (color, label) in styles.items():
        sel = sorted((r for r in rows if (r.get("mode"), r.get("policy")) == key),
                     key=lambda r: r["steps"])
        meas = [(r["steps"], r["wall_s"]) for r in sel if r.get("time") == "measured"]
        extr = [(r["steps"], r["wall_s"]) for r in sel
                if r.get("wall_s") and r.get("time", "").startswith("extrapolated")]
        if meas:
            a1.loglog(*zip(*meas), "o-", color=color, label=f"{label} (measured)")
        if extr:
            a1.loglog(*zip(*extr), "o", mfc="none", color=color, label=f"{label} (extrapolated)")
        mem = [(r["steps"], r["xla_peak_mb"]) for r in sel if "xla_peak_mb" in r]
        if mem:
            a2.loglog(*zip(*mem), "s-", color=color, label=label)
        rss = [(r["steps"], r["rss_peak_mb"]) for r in sel if "rss_peak_mb" in r]
        if rss:
            a2.loglog(*zip(*rss), "^", mfc="none", color=color)
    a1.set_xlabel("steps")
    a1.set_ylabel("wall time of one call (s)")
    a1.legend(fontsize=7)
    a1.grid(True, which="both", alpha=0.3)
    a2.set_xlabel("steps")
    a2.set_ylabel("memory (MB): XLA peak (squares), process peak RSS (triangles)")
    a2.legend(fontsize=7)
    a2.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"Differentiable rollout, {what}, float64, 2-core CPU", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--particles", type=int, default=5000)
    ap.add_argument("--steps", type=int, nargs="+", default=[1000, 4000])
    ap.add_argument("--small-none", type=int, nargs="*", default=[40],
                    help="step counts at which 'none' (and the others, for the ratio) are run")
    ap.add_argument("--run-big", nargs="*", default=[], choices=["step", "sqrt"],
                    help="policies whose gradient is also run at the largest step count (slow)")
    ap.add_argument("--timeout", type=int, default=5400)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--case", help="a case of cases/ instead of the 5k dam break (with --dr, "
                    "--dt: its calibration's spacing and fixed step)")
    ap.add_argument("--dr", type=float)
    ap.add_argument("--dt", type=float)
    a = ap.parse_args(argv)
    if a.case and not (a.dr and a.dt):
        ap.error("--case needs --dr and --dt")
    if a.worker:
        print(json.dumps(worker(json.loads(a.worker))), flush=True)
        return
    results = []
    t_start = time.perf_counter()
    case = dict(case=a.case, dr=a.dr, dt=a.dt) if a.case else None
    for cfg in plan(a.steps, a.run_big, a.particles, a.small_none, case):
        r = _run_sub(cfg, a.timeout)
        results.append(r)
        shown = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()
                 if k in ("mode", "policy", "steps", "run", "compile_s", "xla_peak_mb",
                          "wall_s", "rss_peak_mb", "code", "error")}
        print(json.dumps(shown), flush=True)
    rows = summarise(results)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(),
            "load_average_at_end": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M"),
            "total_s": time.perf_counter() - t_start,
            "note": "shared 2-core CPU machine: absolute times are noisy (see the load "
                    "average); memory figures are exact (XLA buffer assignment)"}
    stem = "gradient_cost" + (f"_{a.case}" if a.case else "")
    if case:
        meta["scene"] = case
    (out / f"{stem}.json").write_text(json.dumps({"meta": meta, "rows": rows,
                                                  "raw": results}, indent=2))
    plot(rows, out / f"{stem}.png", "~5k particles" if not a.case
         else f"{a.case} at dr = {a.dr:g} m, fixed dt = {a.dt:g} s")


if __name__ == "__main__":
    main()
