"""Command line: ``jisph list`` and ``jisph run CASE --out DIR [--dr DR] [--t-end T]``.

Exit codes: 0 success; 2 bad input (one-line reason); 3 the simulation stopped (its message).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time

CASES = {
    "ozmen_cagatay_2014": "dry-bed dam break over a triangular hump, open end (Ozmen-Cagatay "
                          "et al. 2014; paper case 1)",
    "martin_moyce_1952": "column H = 2a collapsing on a flat dry bed, front against Martin & "
                         "Moyce (1952)",
    "still_tank": "1 m x 0.5 m water at rest: hydrostatic pressure, nothing moves",
}

OZMEN_STATIONS_X = (-0.6, 0.6, 3.0, 6.0, 7.0, 8.0)  # X = x / h0, from the paper
OZMEN_PROFILE_T = (15.16, 17.54, 20.67, 23.05, 29.69, 35.83, 41.84, 49.99)  # T = t sqrt(g/h0)
GAUGE_INTERVAL = 0.02  # s: the level is sampled along the channel this often


def _fail(msg: str, code: int = 2):
    print(f"jisph: error: {msg}", file=sys.stderr)
    sys.exit(code)


def _write_csv(path: pathlib.Path, header_lines, columns: dict):
    import numpy as np

    tmp = path.with_suffix(path.suffix + ".tmp")
    names = list(columns)
    data = np.column_stack([np.asarray(columns[k], float) for k in names])
    with open(tmp, "w") as fh:
        for line in header_lines:
            fh.write(f"# {line}\n")
        fh.write(",".join(names) + "\n")
        for row in data:
            fh.write(",".join(f"{v:.6g}" for v in row) + "\n")
    os.replace(tmp, path)


def run_ozmen(args, out: pathlib.Path):
    import numpy as np

    import jisph
    from jisph import _scenes as S

    dr = args.dr or 0.02
    t_end = args.t_end or 9.5
    scene = S.ozmen_cagatay_2014(dr=dr)
    h0 = scene.info["geometry"]["h0"]
    tscale = math.sqrt(9.81 / h0)
    sim = scene.simulation(chunk_steps=64)
    x_st = np.array(OZMEN_STATIONS_X) * h0
    x_prof = np.arange(-scene.info["geometry"]["reservoir"], scene.info["geometry"]["downstream"],
                       dr)
    t_prof = [T / tscale for T in OZMEN_PROFILE_T if T / tscale <= t_end + 1e-9]
    times = np.round(np.arange(GAUGE_INTERVAL, t_end + 1e-9, GAUGE_INTERVAL), 10)
    from jisph._data import read_csv

    ritter = read_csv("ritter_dry_h0_0p25.csv", required=("t_s", "x_m", "h_m"))
    # Ritter applies until the flow feels the hump: the front reaches its toe at about 0.9 s
    t_ritter = sorted(t for t in set(ritter["t_s"].tolist()) if t <= min(0.8, t_end))
    ritter_levels = {}
    times = np.unique(np.concatenate([times, t_prof, t_ritter]))
    n_fluid = scene.geometry.n_fluid
    gauges, profiles, snaps, outflow = [], {}, {}, []
    failure = None
    t0 = time.perf_counter()
    last_print = 0.0
    for t in times:
        try:
            s = sim.advance(float(t))
        except jisph.SimulationError as e:
            failure = str(e)
            times = times[:len(gauges)]
            break
        gauges.append(S.level(s, x_st, dr) / h0)
        gone = n_fluid - int(np.sum(np.asarray(s.active)[:n_fluid]))
        outflow.append((gone - sim.lost) * dr * dr)  # lost particles are not outflow
        for tr in t_ritter:
            if abs(t - tr) < 1e-9:
                m = (ritter["t_s"] == tr) & (ritter["h_m"] > 2 * dr) & (ritter["x_m"] < 1.4)
                ritter_levels[tr] = (ritter["x_m"][m], ritter["h_m"][m],
                                     S.level(s, ritter["x_m"][m], dr))
        if any(abs(t - tp) < 1e-9 for tp in t_prof):
            profiles[t] = S.level(s, x_prof, dr) / h0
        if any(abs(t - ts) < 1e-9 for ts in (0.9, 1.36, 2.8)) or (
                len(t_prof) and abs(t - t_prof[0]) < 1e-9):
            snaps[t] = (np.asarray(s.position), np.asarray(s.pressure), np.asarray(s.kind),
                        np.asarray(s.active))
        if not args.quiet and (t - last_print >= 0.5 or t == times[-1]):
            last_print = t
            el = time.perf_counter() - t0
            print(f"t = {t:5.2f} / {t_end} s  steps {sim.steps}  wall {el:6.1f} s  "
                  f"CG {np.mean(sim.history['cg_iterations'][-200:]):.0f} it  "
                  f"outflow {outflow[-1]:.4f} m^2", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    gauges = np.array(gauges)
    prov = [f"jisph {jisph.__version__}: ozmen_cagatay_2014, dr = {dr} m (h0/dr = {h0 / dr:.1f})",
            "level = water-surface elevation above the channel floor / h0 (h0 = 0.25 m)",
            "T = t sqrt(g/h0); X = x/h0 with x from the gate"]
    _write_csv(out / "gauges.csv", prov, dict(
        t_s=times, T=times * tscale, **{f"X={X:g}": gauges[:, k]
                                        for k, X in enumerate(OZMEN_STATIONS_X)},
        outflow_m2=outflow))
    if profiles:
        _write_csv(out / "profiles.csv", prov, dict(
            x_m=x_prof, X=x_prof / h0, **{f"T={t * tscale:.2f}": v for t, v in profiles.items()}))
    comparison = compare_ritter(ritter_levels, out, prov)
    plots(out, times * tscale, gauges, x_prof, profiles, tscale, snaps, scene, h0)
    summary = dict(case="ozmen_cagatay_2014", dr=dr, t_end=t_end, n_particles=scene.state.n,
                   n_fluid=n_fluid, steps=sim.steps, wall_s=round(wall, 1),
                   cg_mean=float(np.mean(sim.history["cg_iterations"])),
                   cg_max=int(np.max(sim.history["cg_iterations"])),
                   cg_failures=sim.cg_failures, reallocations=sim.reallocations,
                   lost_particles=sim.lost,
                   outflow_m2=outflow[-1] if outflow else 0.0, ritter=comparison,
                   stopped=failure, t_reached=float(times[-1]) if len(times) else 0.0,
                   note="no measured Ozmen-Cagatay series is in the shared data; the level "
                        "before the hump is compared with Ritter's dry-bed solution")
    tmp = out / "run.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=float))
    os.replace(tmp, out / "run.json")
    print(json.dumps({k: summary[k] for k in ("steps", "wall_s", "cg_mean", "ritter")},
                     default=float))
    if failure:
        _fail(f"{failure}; outputs up to t = {times[-1] if len(times) else 0:.2f} s are in "
              f"{out}", 3)


def compare_ritter(ritter_levels, out, prov):
    """Eq. (22) against Ritter (1892) at the times and places before the flow feels the hump."""
    import numpy as np

    from jisph._validate import relative_error

    if not ritter_levels:
        return {}
    t = np.concatenate([np.full(len(v[0]), k) for k, v in ritter_levels.items()])
    x, h, lv = (np.concatenate([v[i] for v in ritter_levels.values()]) for i in range(3))
    err = relative_error(lv, h)
    _write_csv(out / "comparison_ritter.csv",
               prov + ["Ritter (1892) dry-bed solution, h > 2 dr, x < hump toe, t <= 0.8 s",
                       "error = eq. (22) |h_computed - h_Ritter| / h_Ritter"],
               dict(t_s=t, x_m=x, h_ritter_m=h, h_computed_m=lv, rel_error=err))
    return dict(points=int(len(err)), mean=float(err.mean()), max=float(err.max()))


def plots(out, T, gauges, x_prof, profiles, tscale, snaps, scene, h0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(len(OZMEN_STATIONS_X), 1, figsize=(8, 10), sharex=True)
    for k, (ax, X) in enumerate(zip(axes, OZMEN_STATIONS_X)):
        ax.plot(T, gauges[:, k], "b-", lw=1, label="jisph")
        ax.set_ylabel(f"h/h0 at X={X:g}")
    axes[-1].set_xlabel("T = t sqrt(g/h0)")
    axes[0].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "gauges.png", dpi=90)
    plt.close(fig)
    bed = np.interp(x_prof, scene.geometry.polylines[0][1:, 0], scene.geometry.polylines[0][1:, 1])
    fig, axes = plt.subplots(max(1, len(profiles)), 1, figsize=(9, 1.6 * max(1, len(profiles))),
                             sharex=True, squeeze=False)
    for ax, (t, v) in zip(axes[:, 0], profiles.items()):
        ax.fill_between(x_prof / h0, 0, bed / h0, color="0.6")
        ax.plot(x_prof / h0, v, "b-", lw=1)
        ax.set_ylabel(f"T={t * tscale:.2f}")
        ax.set_ylim(0, 1.1)
    axes[-1, 0].set_xlabel("X = x/h0")
    fig.tight_layout()
    fig.savefig(out / "profiles.png", dpi=90)
    plt.close(fig)
    for t, (x, p, k, act) in snaps.items():
        fig, ax = plt.subplots(figsize=(12, 2.6))
        sol = k != 0
        ax.scatter(x[sol, 0], x[sol, 1], s=1, c="k")
        fl = (k == 0) & act
        sc = ax.scatter(x[fl, 0], x[fl, 1], s=2, c=p[fl], cmap="viridis")
        fig.colorbar(sc, ax=ax, label="pressure (Pa)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_ylim(-0.05, 0.45)
        ax.set_title(f"t = {t:.2f} s")
        fig.tight_layout()
        fig.savefig(out / f"snapshot_t{t:.2f}.png", dpi=90)
        plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="jisph", description=__doc__.splitlines()[0])
    ap.add_argument("--version", action="store_true")
    sub = ap.add_subparsers(dest="cmd")
    sub.add_parser("list", help="the cases with one-line descriptions")
    r = sub.add_parser("run", help="run a case and write its outputs")
    r.add_argument("case")
    r.add_argument("--out", required=True)
    r.add_argument("--dr", type=float)
    r.add_argument("--t-end", type=float)
    r.add_argument("--force", action="store_true", help="write into an existing directory")
    r.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.version:
        from importlib.metadata import version

        print(version("jisph"))
        return 0
    if args.cmd == "list":
        for k, v in CASES.items():
            print(f"{k:22s} {v}")
        return 0
    if args.cmd != "run":
        ap.print_help()
        return 2
    if args.case not in CASES:
        _fail(f"unknown case {args.case!r}; known: {', '.join(CASES)}")
    if args.case != "ozmen_cagatay_2014":
        _fail(f"case {args.case!r} is not yet runnable from the CLI (only ozmen_cagatay_2014)")
    for name in ("dr", "t_end"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            _fail(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    out = pathlib.Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        _fail(f"output directory {out} exists and is not empty; pass --force to write into it")
    out.mkdir(parents=True, exist_ok=True)
    run_ozmen(args, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
