"""Peer comparison: jisph against PySPH 1.0b2's `dam_break_2d` (sisph, iisph, wcsph; OpenMP on
and off) on the same geometry and spacing, in one run on one machine, sequentially.

    bash benchmarks/peer/setup.sh            # once: PySPH in benchmarks/peer/.venv-pysph
    python -m benchmarks.peer.compare        # full run (about 40 min on 2 cores)
    python -m benchmarks.peer.compare --quick  # smoke check: coarse spacing, T_end = 0.9

Writes benchmarks/results/peer.json and peer.png (peer_quick.* with --quick). Each run is a
subprocess (PySPH in its own venv, jisph in this one); per-run JSON files are kept in
benchmarks/peer/runs/ (git-ignored) and `--reuse` takes them instead of rerunning; a failed or
timed-out run is kept there too (`*.failed.json`). `--merge` runs nothing and writes peer.json
from the per-run results that are there (a run in parts: e.g. iisph alone with a shorter
`--timeout`, then the rest).

Measured per run: particles, dx, the dt actually used (min/mean/max), steps, wall time, wall
time per simulated second, and the front-position error of eq. (22) against Martin & Moyce
(1952) as in `jisph._validate.martin_moyce`: T = t sqrt(2 g / a), Z = front / a, both series,
every measured point with T <= T_end and Z < L/a - 1 (the front still one column width from
the end wall), front sampled every 0.1 in T and interpolated linearly. a = a_eff, the width of
the fluid lattice (see peer_geometry.py), for both codes.

Wall time per simulated second excludes compilation for both codes: PySPH's solve loop only
(its code generation and C compilation happen in `setup`, cached in ~/.pysph); jisph's time
loop after the first output interval, which holds the JAX compilation. Both with compilation
included are also recorded. The machine is shared: the load average before and after each
run is recorded; compare ratios from one run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import resource
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent.parent
RESULTS = ROOT / "benchmarks" / "results"
RUNS = HERE / "runs"
PYSPH_PY = HERE / ".venv-pysph" / "bin" / "python"

sys.path.insert(0, str(HERE))
sys.path.insert(1, str(ROOT))
import peer_geometry as pg  # noqa: E402

from benchmarks._common import cpu_model  # noqa: E402

T_END = 2.4  # last measured point compared: T = 2.283 (Z = 2.689 < L/a - 1 = 2.92)
T_END_QUICK = 0.9  # first measured points at T = 0.832 and 0.849
DT_GRID = 0.1  # front sampled every 0.1 in T, as in jisph._validate.martin_moyce


def machine():
    model = cpu_model()
    nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    mem = "?"
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 2 ** 20:.1f} GiB"
    except OSError:
        pass
    return dict(cpu_model=model, nproc=int(nproc) if nproc.isdigit() else nproc, memory=mem,
                platform=platform.platform(), python=platform.python_version())


def loadavg():
    try:
        return [float(v) for v in open("/proc/loadavg").read().split()[:3]]
    except OSError:
        return None


def cpu_times():
    """(busy, total) jiffies of the whole machine from /proc/stat."""
    try:
        v = [int(x) for x in open("/proc/stat").readline().split()[1:]]
    except OSError:
        return None
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return sum(v) - idle, sum(v)


def foreign_load(seconds=3.0):
    """Fraction of the machine's CPU busy over `seconds` while this script runs nothing."""
    a = cpu_times()
    time.sleep(seconds)
    b = cpu_times()
    if a is None or b is None or b[1] == a[1]:
        return None
    return (b[0] - a[0]) / (b[1] - a[1])


def wait_quiet(threshold, max_wait):
    """Wait (up to max_wait s) until the other work on the machine uses < threshold of it."""
    t0 = time.perf_counter()
    busy = foreign_load()
    while busy is not None and busy > threshold and time.perf_counter() - t0 < max_wait:
        print(f"  machine {100 * busy:.0f} % busy with other work; waiting", flush=True)
        time.sleep(20.0)
        busy = foreign_load()
    return dict(busy_before=busy, waited_s=time.perf_counter() - t0)


def git_state():
    def run(*a):
        r = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True)
        return r.stdout.strip()

    return dict(commit=run("rev-parse", "HEAD"),
                jisph_uncommitted=run("status", "--porcelain", "--", "jisph").splitlines())


# -- the runs ----------------------------------------------------------------------------------
def plan(quick, full=False):
    """(name, code, scheme, threads, spacing key, extra) in the order they run.

    Default: every variant at the coarse spacing; at the fine one jisph, sisph and wcsph with
    2 OpenMP threads (serial PySPH and iisph there only with `full`, to keep the run near 40
    minutes; the serial/OpenMP ratio is measured at the coarse spacing)."""
    sisph_dt = {"dt": 1e-3}
    if quick:
        runs = [("jisph", "jisph", "isph", None, "coarse", {})]
        for s in ("sisph", "wcsph", "iisph"):
            for th in (2, 1):
                runs.append((f"pysph-{s}", "pysph", s, th, "coarse",
                             sisph_dt if s == "sisph" else {}))
        return runs
    runs = []
    for key in ("coarse", "fine"):
        runs.append(("jisph", "jisph", "isph", None, key, {}))
        if key == "coarse":
            # measured: the default blows up in the reservoir before the front reaches the
            # end wall (a reservoir-wide pressure mode that flips sign between steps, from
            # t = 0.39 s); with the clamp of negative pressures (the hump case's setting) it
            # runs to the end
            runs.append(("jisph-clamp", "jisph", "isph + clamp", None, key, {"clamp": True}))
            # CFL 0.2 (default 0.1: mean dt 3.2e-4 against PySPH sisph's 1e-3). Measured: 0.3
            # stops at t = 0.187 s (STEP_TOO_LARGE: 0.3 h is 0.36 dr per step, past the
            # default max_step_displacement of 0.25 dr that the neighbour list is built for)
            runs.append(("jisph-cfl0.2", "jisph", "isph, CFL 0.2", None, key, {"cfl": 0.2}))
        thread_sets = (2, 1) if key == "coarse" or full else (2,)
        # sisph at dt = 1e-3: what the example actually runs (its own dt is lost, see
        # pysph_dam_break.py) and what the reference figures were measured at
        for th in thread_sets:
            runs.append(("pysph-sisph", "pysph", "sisph", th, key, sisph_dt))
        if key == "coarse" or full:
            # the dt the example intends for sisph, 0.125 h / vref
            runs.append(("pysph-sisph-intended-dt", "pysph", "sisph", 2, key, {}))
        for s in ("wcsph", "iisph"):
            if s == "iisph" and key == "fine" and not full:
                continue
            for th in thread_sets:
                runs.append((f"pysph-{s}", "pysph", s, th, key, {}))
    return runs


def run_one(name, code, scheme, threads, key, extra, T_end, reuse, timeout, quiet=(0.15, 300)):
    dx = pg.SPACINGS[key]
    a = pg.lattice(dx)["a_eff"]
    tf = T_end / pg.t_scale(a)
    tag = f"{name}-{key}-T{T_end:g}" + (f"-{threads}t" if threads else "")
    out = RUNS / f"{tag}.json"
    failed_out = RUNS / f"{tag}.failed.json"  # a failed or timed-out run, kept for --reuse
    if reuse and out.exists():
        print(f"[reuse] {tag}", flush=True)
        return json.loads(out.read_text())
    if reuse and failed_out.exists():
        print(f"[reuse] {tag} (failed: {failed_out.name})", flush=True)
        return json.loads(failed_out.read_text())
    RUNS.mkdir(parents=True, exist_ok=True)
    if code == "jisph":
        cmd = [sys.executable, str(HERE / "jisph_dam_break.py"), "--dx", repr(dx),
               "--tf", repr(tf), "--dT", repr(DT_GRID), "--out", str(out)]
        if extra.get("clamp"):
            cmd.append("--clamp")
        if "cfl" in extra:
            cmd += ["--cfl", repr(extra["cfl"])]
        env = dict(os.environ)
    else:
        cmd = [str(PYSPH_PY), str(HERE / "pysph_dam_break.py"), "--scheme", scheme,
               "--dx", repr(dx), "--tf", repr(tf), "--threads", str(threads), "--out", str(out),
               "--workdir", str(RUNS / f"{tag}_output")]
        if "dt" in extra:
            cmd += ["--dt", repr(extra["dt"])]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    print(f"[run] {tag}: {' '.join(cmd[1:])}", flush=True)
    q = wait_quiet(*quiet)
    la0, c0, r0 = loadavg(), cpu_times(), resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=timeout)
        rc, tail = p.returncode, (p.stdout + p.stderr)[-3000:]
    except subprocess.TimeoutExpired as e:
        rc, tail = "timeout", str(e)[-3000:]
    process_s = time.perf_counter() - t0
    c1, r1 = cpu_times(), resource.getrusage(resource.RUSAGE_CHILDREN)
    own = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    ncpu = os.cpu_count() or 1
    hz = os.sysconf("SC_CLK_TCK")
    foreign = None
    if c0 and c1 and c1[1] > c0[1]:
        # other processes' share of the machine while this run ran (0: it had the machine)
        foreign = max(0.0, ((c1[0] - c0[0]) / hz - own) / ((c1[1] - c0[1]) / hz))
    if rc != 0 or not out.exists():
        print(f"  FAILED ({rc}):\n{tail}", flush=True)
        r = dict(name=name, code=code, scheme=scheme, threads=threads, spacing=key, dx=dx,
                 failed=True, returncode=rc, log_tail=tail, process_s=process_s,
                 timeout_s=timeout, T_end=T_end, command=" ".join(cmd),
                 date=datetime.datetime.now().strftime("%Y-%m-%d %H:%M"))
        failed_out.write_text(json.dumps(r, indent=1))
        return r
    failed_out.unlink(missing_ok=True)
    r = json.loads(out.read_text())
    r.update(name=name, spacing=key, T_end=T_end, process_s=process_s, loadavg_before=la0,
             loadavg_after=loadavg(), command=" ".join(cmd), cpu_s=own,
             cpu_per_wall=own / process_s, foreign_cpu_fraction=foreign,
             busy_before=q["busy_before"], waited_for_quiet_s=q["waited_s"], ncpu=ncpu)
    out.write_text(json.dumps(r, indent=1))
    return r


# -- error against Martin & Moyce ----------------------------------------------------------------
def cluster_front(snap_file, link=1.5):
    """Front of the largest connected body of fluid (linking length link·dx) at each snapshot:
    its max x + dx/2 from the wall face. Drops sprayed particles ahead of the surge."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    f = np.load(snap_file)
    dx, x_face = float(f["dx"]), float(f["wall_face_x"])
    fronts, detached = [], []
    for x, y in zip(f["x"], f["y"]):
        ok = np.isfinite(x) & np.isfinite(y)
        p = np.stack([x[ok], y[ok]], axis=1).astype(np.float64)
        pairs = cKDTree(p).query_pairs(link * dx, output_type="ndarray")
        n = len(p)
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, lab = connected_components(g, directed=False)
        big = lab == np.argmax(np.bincount(lab))
        fronts.append(float(p[big, 0].max() + 0.5 * dx - x_face))
        detached.append(int(n - big.sum()))
    return np.asarray(f["t"], float), np.asarray(fronts), detached


def errors(r, data, front="max_x"):
    """Eq. (22) against both series, as jisph._validate.martin_moyce.

    front: "max_x" (max x of all fluid particles + dx/2; every step for PySPH, every 0.1 in T
    for jisph) or "cluster" (largest connected body, from the snapshots every 0.1 in T)."""
    from jisph._validate import relative_error

    a = r["geometry"]["a_eff"]
    L = r["geometry"]["tank_length"]
    ts = pg.t_scale(a)
    if front == "cluster":
        t, fr, detached = cluster_front(r["snapshots"])
        T, Z = t * ts, fr / a
    else:
        T = np.asarray(r["t"]) * ts
        Z = np.asarray(r["front"]) / a
    T_end = r["tf"] * ts
    # the same sampling for both codes: Z on the 0.1 grid of T (jisph outputs there already)
    grid = np.concatenate([[0.0], np.arange(DT_GRID, T_end - 1e-9, DT_GRID), [T_end]])
    if T[0] > 0.0:  # PySPH's per-step series starts after the first step
        z0 = r["front_x0"] / a if r["code"] == "pysph" else Z[0]
        T, Z = np.concatenate([[0.0], T]), np.concatenate([[z0], Z])
    Zg = np.interp(grid, T, Z)
    out = dict(T=grid.tolist(), Z=Zg.tolist(), series={})
    if front == "cluster":
        out["detached_particles"] = detached
    all_err = []
    for name in np.unique(data["series"]):
        m = (data["series"] == name) & (data["T"] <= T_end + 1e-9)
        keep = m & (data["Z"] < L / a - 1.0)
        if not keep.any():
            continue
        zc = np.interp(data["T"][keep], grid, Zg)
        err = relative_error(zc, data["Z"][keep])
        out["series"][str(name)] = dict(T=data["T"][keep].tolist(), Z=data["Z"][keep].tolist(),
                                        Z_computed=zc.tolist(), error=err.tolist(),
                                        mean=float(err.mean()), max=float(err.max()))
        all_err.append(err)
    if all_err:
        e = np.concatenate(all_err)
        out.update(mean=float(e.mean()), max=float(e.max()), n_points=int(len(e)),
                   T_last_point=float(max(max(s["T"]) for s in out["series"].values())))
    return out


def summarise(r, data):
    if r.get("failed"):
        return dict(r)
    sim_s = r["tf"]
    e = errors(r, data)
    ec = errors(r, data, front="cluster")
    row = dict(name=r["name"], code=r["code"], scheme=r["scheme"],
               threads=r["threads"], openmp=r.get("openmp"), spacing=r["spacing"],
               dx=r["dx"], n_fluid=r["n_fluid"], n_particles=r["n_particles"],
               dt_min=r["dt_min"], dt_mean=r["dt_mean"], dt_max=r["dt_max"],
               steps=r["steps"], sim_s=sim_s, T_end=r["T_end"], finite=r["finite"],
               loadavg_before=r["loadavg_before"], loadavg_after=r["loadavg_after"],
               process_s=r["process_s"], command=r["command"])
    if r["code"] == "pysph":
        row.update(dt_requested=r["dt_requested"], dt_intended_by_example=r[
            "dt_intended_by_example"], setup_s=r["setup_s"], wall_s=r["solve_s"],
            wall_incl_compile_s=r["setup_s"] + r["solve_s"],
            wall_per_sim_s=r["solve_s"] / sim_s,
            wall_per_sim_s_incl_compile=(r["setup_s"] + r["solve_s"]) / sim_s,
            per_step_s=r["solve_s"] / r["steps"], checks=r["checks"])
    else:
        row.update(wall_s=r["wall_s"], wall_incl_compile_s=r["wall_s"],
                   compile_estimate_s=r["compile_estimate_s"],
                   wall_per_sim_s=r["steady_s_per_sim_s"],
                   wall_per_sim_s_incl_compile=r["wall_s"] / sim_s,
                   per_step_s=r["per_step_s"], cg_mean=r["cg_mean"], cg_max=r["cg_max"],
                   reallocations=r["reallocations"], traces=r["traces"], lost=r["lost"],
                   dtype=r["dtype"], jax=r["jax"], backend=r["backend"])
    row["particle_steps_per_s"] = r["n_particles"] * r["steps"] / row["wall_s"]
    row.update(error_mean=e.get("mean"), error_max=e.get("max"), error_points=e.get("n_points"),
               T_last_point=e.get("T_last_point"), front=dict(T=e["T"], Z=e["Z"]),
               error_series={k: dict(mean=v["mean"], max=v["max"]) for k, v in
                             e["series"].items()},
               cluster_error_mean=ec.get("mean"), cluster_error_max=ec.get("max"),
               front_cluster=dict(T=ec["T"], Z=ec["Z"]),
               detached_particles_last=ec["detached_particles"][-1],
               detached_particles_max=max(ec["detached_particles"]),
               foreign_cpu_fraction=r.get("foreign_cpu_fraction"),
               # CPU time of the whole process (startup and compilation included) per
               # simulated second: less sensitive than wall time to other work on the machine
               cpu_s=r.get("cpu_s"), cpu_per_sim_s=(r["cpu_s"] / sim_s if r.get("cpu_s")
                                                    else None),
               cpu_per_wall=r.get("cpu_per_wall"), busy_before=r.get("busy_before"),
               geometry=r["geometry"])
    return row


def ratios(rows):
    """jisph wall per simulated second over each PySPH run's, per spacing."""
    out = {}
    for key in pg.SPACINGS:
        j = [r for r in rows if r["code"] == "jisph" and r["spacing"] == key and not
             r.get("failed")]
        p = [r for r in rows if r["code"] == "pysph" and r["spacing"] == key and not
             r.get("failed")]
        if not j or not p:
            continue
        variants = {r["name"]: dict(wall_per_sim_s=r["wall_per_sim_s"],
                                    error_mean=r["error_mean"])
                    for r in j}
        j = j[0]  # the defaults
        fastest = min(p, key=lambda r: r["wall_per_sim_s"])
        for v in variants.values():
            v["over_fastest_pysph"] = v["wall_per_sim_s"] / fastest["wall_per_sim_s"]
        out[key] = dict(
            jisph_run=j["name"], jisph_failed=[r["name"] for r in rows if r["code"] == "jisph"
                                               and r["spacing"] == key and r.get("failed")],
            jisph_wall_per_sim_s=j["wall_per_sim_s"], jisph_error_mean=j["error_mean"],
            fastest_pysph=f"{fastest['name']} ({fastest['threads']} threads)",
            fastest_pysph_wall_per_sim_s=fastest["wall_per_sim_s"],
            fastest_pysph_error_mean=fastest["error_mean"],
            jisph_over_fastest_pysph=j["wall_per_sim_s"] / fastest["wall_per_sim_s"],
            jisph_cluster_error_mean=j["cluster_error_mean"],
            fastest_pysph_cluster_error_mean=fastest["cluster_error_mean"],
            jisph_variants=variants,
            jisph_over_each={f"{r['name']} {r['threads']}t":
                             j["wall_per_sim_s"] / r["wall_per_sim_s"] for r in p},
            aim_met=None if j["error_mean"] is None or fastest["error_mean"] is None else
            bool(j["wall_per_sim_s"] <= 0.5 * fastest["wall_per_sim_s"] and
                 j["error_mean"] <= fastest["error_mean"]))
    return out


# -- report --------------------------------------------------------------------------------------
def table(rows):
    head = (f"{'run':26s} {'spacing':7s} {'thr':>3s} {'fluid':>6s} {'total':>6s} "
            f"{'dt mean':>9s} {'dt min':>9s} {'steps':>6s} {'wall s':>8s} {'s/sim s':>8s} "
            f"{'incl.cmp':>8s} {'err mean':>8s} {'err max':>8s} {'clu mean':>8s} "
            f"{'clu max':>8s} {'cpu/sim':>8s} {'other%':>6s}")
    lines = [head]
    for r in rows:
        if r.get("failed"):
            lines.append(f"{r['name']:26s} {r['spacing']:7s} {str(r['threads']):>3s} FAILED "
                         f"({r['returncode']})")
            continue
        thr = str(r["threads"]) if r["code"] == "pysph" else "xla"
        lines.append(
            f"{r['name']:26s} {r['spacing']:7s} {thr:>3s} {r['n_fluid']:6d} "
            f"{r['n_particles']:6d} {r['dt_mean']:9.3e} {r['dt_min']:9.2e} {r['steps']:6d} "
            f"{r['wall_s']:8.1f} {r['wall_per_sim_s']:8.1f} "
            f"{r['wall_per_sim_s_incl_compile']:8.1f} "
            f"{100 * (r['error_mean'] or float('nan')):7.2f}% "
            f"{100 * (r['error_max'] or float('nan')):7.2f}% "
            f"{100 * (r['cluster_error_mean'] or float('nan')):7.2f}% "
            f"{100 * (r['cluster_error_max'] or float('nan')):7.2f}% "
            f"{(r['cpu_per_sim_s'] or float('nan')):8.1f} "
            f"{100 * (r['foreign_cpu_fraction'] or 0.0):6.0f}")
    return "\n".join(lines)


def plot(rows, data, path, meta):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if not r.get("failed")]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.2))
    colours = {"jisph": "k", "pysph-sisph": "tab:blue", "pysph-sisph-intended-dt": "tab:cyan",
               "pysph-wcsph": "tab:red", "pysph-iisph": "tab:green"}
    marks = {"coarse": "o", "fine": "s"}
    for r in ok:
        if r["error_mean"] is None:
            continue
        c = colours.get(r["name"], "tab:gray")
        filled = r["code"] == "jisph" or (r["threads"] or 1) > 1
        ax.scatter(r["wall_per_sim_s"], 100 * r["error_mean"], s=70, marker=marks[r["spacing"]],
                   facecolors=c if filled else "none", edgecolors=c, zorder=3)
        label = r["name"].replace("pysph-", "") + (
            f" {r['threads']}t" if r["code"] == "pysph" else "")
        if r.get("cluster_error_mean") is not None:
            ax.plot([r["wall_per_sim_s"]] * 2, [100 * r["error_mean"],
                    100 * r["cluster_error_mean"]], color=c, lw=0.6, alpha=0.6)
            ax.scatter(r["wall_per_sim_s"], 100 * r["cluster_error_mean"], s=18, marker="x",
                       color=c, zorder=3)
        ax.annotate(f"{label}\n{r['n_fluid'] / 1000:.1f}k", (r["wall_per_sim_s"],
                    100 * r["error_mean"]), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("wall time per simulated second (s), compilation excluded")
    ax.set_ylabel("front position: mean error eq. (22) vs Martin & Moyce (%)")
    ax.set_title("circles %.1fk, squares %.1fk fluid particles; open = PySPH serial;\n"
                 "x = error of the largest connected body's front (spray dropped)" % (
        pg.lattice(pg.SPACINGS["coarse"])["n_fluid"] / 1e3,
        pg.lattice(pg.SPACINGS["fine"])["n_fluid"] / 1e3), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    for r in ok:
        if r["code"] == "pysph" and r["threads"] == 1:
            continue
        c = colours.get(r["name"], "tab:gray")
        bx.plot(r["front"]["T"], r["front"]["Z"], color=c,
                ls="-" if r["spacing"] == "coarse" else "--", lw=1.2,
                label=f"{r['name'].replace('pysph-', 'PySPH ')} {r['n_fluid'] / 1000:.1f}k")
        fc = r.get("front_cluster")
        if fc and np.max(np.abs(np.interp(r["front"]["T"], fc["T"], fc["Z"]) -
                                np.asarray(r["front"]["Z"]))) > 0.02:
            bx.plot(fc["T"], fc["Z"], color=c, ls=":", lw=1.2,
                    label="  (largest connected body)")
    for name, mk in zip(np.unique(data["series"]), ("^", "v")):
        m = data["series"] == name
        bx.plot(data["T"][m], data["Z"][m], mk, color="0.4", mfc="none",
                label=f"Martin & Moyce {name}")
    T_end = max(r["T_end"] for r in ok)
    bx.set_xlim(0, T_end + 0.2)
    bx.set_ylim(0.9, max(3.2, max(max(r["front"]["Z"]) for r in ok) + 0.1))
    bx.set_xlabel("T = t sqrt(2g/a)")
    bx.set_ylabel("Z = front / a")
    bx.legend(fontsize=7)
    bx.grid(True, alpha=0.3)
    other = [r["foreign_cpu_fraction"] for r in ok if r.get("foreign_cpu_fraction") is not None]
    load = (f"; other work took {100 * min(other):.0f}-{100 * max(other):.0f} % of the machine "
            "during the runs" if other else "")
    fig.suptitle(f"jisph vs PySPH 1.0b2 dam_break_2d on {meta['machine']['nproc']} cores "
                 f"({meta['machine']['cpu_model']}), {meta['date']}{load}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description="jisph against PySPH 1.0b2 dam_break_2d: wall "
                                 "time per simulated second and front error vs Martin & Moyce")
    ap.add_argument("--quick", action="store_true",
                    help=f"smoke check: coarse spacing only, T_end = {T_END_QUICK}")
    ap.add_argument("--T-end", type=float, default=None,
                    help=f"dimensionless end time T = t sqrt(2g/a) (default {T_END}; "
                         f"{T_END_QUICK} with --quick)")
    ap.add_argument("--T-end-fine", type=float, default=None,
                    help="end time at the fine spacing (default: --T-end)")
    ap.add_argument("--full", action="store_true",
                    help="also serial PySPH, iisph and sisph at its intended dt at the fine "
                         "spacing (about 20 min more)")
    ap.add_argument("--quiet-threshold", type=float, default=0.15,
                    help="before each run wait until other work uses less than this fraction "
                         "of the machine ...")
    ap.add_argument("--quiet-wait", type=float, default=300.0, help="... for at most this (s)")
    ap.add_argument("--reuse", action="store_true",
                    help="take per-run results already in benchmarks/peer/runs/")
    ap.add_argument("--merge", action="store_true",
                    help="run nothing: write peer.json from the per-run results already in "
                         "benchmarks/peer/runs/ (those of the plan that are there; the others "
                         "are listed as missing)")
    ap.add_argument("--only", nargs="*", default=None,
                    help="run only these names (jisph, pysph-sisph, ...)")
    ap.add_argument("--spacings", nargs="*", default=None, choices=list(pg.SPACINGS),
                    help="run only these spacings (default: both; with --reuse the others "
                         "are taken from benchmarks/peer/runs/ when there)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="per run (s)")
    args = ap.parse_args(argv)
    if not PYSPH_PY.exists():
        raise SystemExit(f"{PYSPH_PY} missing: run `bash benchmarks/peer/setup.sh` first")
    from jisph._data import read_csv

    data = read_csv("martin_moyce_1952_surge_front.csv", required=("series", "T", "Z"))
    T_end = args.T_end if args.T_end is not None else (T_END_QUICK if args.quick else T_END)
    meta = dict(machine=machine(), date=datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
                git=git_state(), T_end=T_end, quick=args.quick,
                pysph="1.0b2 (benchmarks/peer/.venv-pysph)",
                loadavg_start=loadavg())
    print(json.dumps(meta["machine"]), flush=True)
    t0 = time.perf_counter()
    rows = []
    T_fine = args.T_end_fine if args.T_end_fine is not None else T_end
    meta["T_end_fine"] = T_fine
    missing = []
    for name, code, scheme, th, key, extra in plan(args.quick, args.full):
        if args.only and name not in args.only:
            continue
        if args.merge:
            tag_T = T_fine if key == "fine" else T_end
            tag = f"{name}-{key}-T{tag_T:g}" + (f"-{th}t" if th else "")
            if not any((RUNS / f"{tag}{ext}").exists() for ext in (".json", ".failed.json")):
                missing.append(tag)
                continue
            args.reuse = True
        if args.spacings and key not in args.spacings:
            if not args.reuse:
                continue
            tag_T = T_fine if key == "fine" else T_end
            tag = f"{name}-{key}-T{tag_T:g}" + (f"-{th}t" if th else "")
            if not (RUNS / f"{tag}.json").exists():
                continue
        r = run_one(name, code, scheme, th, key, extra, T_fine if key == "fine" else T_end,
                    args.reuse, args.timeout, quiet=(args.quiet_threshold, args.quiet_wait))
        rows.append(summarise(r, data))
        s = rows[-1]
        if not s.get("failed"):
            err = "n/a" if s["error_mean"] is None else f"{100 * s['error_mean']:.2f} %"
            print(f"  {s['wall_per_sim_s']:.1f} s/sim s, err mean {err}"
                  f", dt mean {s['dt_mean']:.2e}, steps {s['steps']}, load "
                  f"{s['loadavg_before'][0]:.1f}->{s['loadavg_after'][0]:.1f}", flush=True)
    meta["total_s"] = time.perf_counter() - t0
    if missing:
        meta["missing_runs"] = missing
        print("not run (no per-run result):", ", ".join(missing), flush=True)
    meta["loadavg_end"] = loadavg()
    result = dict(meta=meta, geometry_notes=GEOMETRY_NOTES, ratios=ratios(rows), runs=rows)
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "peer_quick" if args.quick else "peer"
    tmp = RESULTS / f"{stem}.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(RESULTS / f"{stem}.json")
    plot(rows, data, RESULTS / f"{stem}.png", meta)
    print(table(rows))
    print(json.dumps(result["ratios"], indent=1))
    print(f"total {meta['total_s']:.0f} s; wrote {RESULTS / (stem + '.json')} and .png")


GEOMETRY_NOTES = [
    "Both: fluid lattice of int(1/dx)+1 x int(2/dx)+1 particles at spacing dx = 1/N, against "
    "the left wall, wall faces taken dx/2 from the first fluid row; a = a_eff = (N+1) dx, "
    "H = (2N+1) dx (PySPH's 1 x 2 m column plus one spacing, as its get_2d_block places "
    "particles on both edges); inner tank length L = 4 - dx.",
    "PySPH: 4 layers of boundary particles (innermost on x = 0, y = 0, x = 4), walls 4 m "
    "high; h = 1.3 dx, m = rho0 dx^2 (set from the spacing; the example keeps those of "
    "dx = 0.03); schemes as configured by the example (wcsph: Tait, c0 = 10 sqrt(2 g H), "
    "alpha = 0.1, WendlandQuintic, PEC, adaptive dt; iisph: QuinticSpline, Euler, adaptive dt, "
    "fluid shifted by dx/4; sisph: QuinticSpline, alpha = 0.05, GTVF, fixed dt), nu = 0.",
    "jisph: column_collapse defaults: ISPH, 1 wall + 2 dummy layers (wall line dr/2 inside "
    "the solid), walls 1.2 H high (the front never reaches them before T_end), h = 1.2 dr, "
    "mu = 1e-3 Pa s, CFL 0.1 on max(v, sqrt(g H)) (jisph-cfl0.2: 0.2), float64.",
    "Front: max x of the fluid + dx/2 from the left wall face, for both.",
]


if __name__ == "__main__":
    main()
