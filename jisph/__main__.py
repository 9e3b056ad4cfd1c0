"""Command line: ``jisph list``, ``jisph run CASE --out DIR``, ``jisph run --resume DIR``,
``jisph validate CASE --out DIR``,
``jisph sweep CASE --vary beta=0.90:0.98:9 --out DIR``,
``jisph calibrate CASE [CASE ...] --out DIR --fit beta,mu [--holdout t>0.3]``,
``jisph plot DIR``.

Exit codes: 0 success; 2 bad input (one-line reason, nothing written); 3 the simulation stopped
(its message; the outputs up to the last good state are written).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import tomllib

import numpy as np
from ._cases import CaseError, available_cases, load_case
from ._output import RunDirectory, atomic_write_text, check_output_dir, write_csv
from ._run import load_result, measure_level, read_case_file, simulate
from ._report import animate, plot_result, summary_line, write_outputs
from ._ensemble import grid_points, params_grid, simulate_batch
from ._calibrate import (Objective, RolloutError, case_data_points, holdout_mask,
                         misfit_summary)
from ._version import __version__


def _fail(msg: str, code: int = 2):
    print(f"jisph: error: {msg}", file=sys.stderr)
    sys.exit(code)


def _parse_set(items):
    out = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        if not sep or not key:
            _fail(f"--set {item!r}: expected key=value (e.g. physics.beta=0.92)")
        try:  # the value is read as a TOML value: 0.92, true, "smooth"; bare words as strings
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out[key.strip()] = value
    return out


def _overrides(args) -> dict:
    over = _parse_set(args.set)
    for name, key in (("dr", "resolution.dr"), ("t_end", "run.t_end"),
                      ("dtype", "solver.dtype")):
        v = getattr(args, name)
        if v is None:
            continue
        if name != "dtype" and not (math.isfinite(v) and v > 0):
            _fail(f"--{name.replace('_', '-')} = {v}: allowed a positive number")
        over[key] = v
    return over


def _run(args):
    resume = getattr(args, "resume", None)
    if resume is not None:
        if args.case is not None or args.out is not None:
            _fail("--resume OUTDIR takes no CASE and no --out (the case and the directory are "
                  "those of the run)")
        if args.dr is not None or args.dtype is not None or args.set:
            _fail("--resume continues the run as it was started: only --t-end may change")
        try:
            case = read_case_file(resume)
            if args.t_end is not None:
                case = case.replace(**_overrides(args))
            run_dir = RunDirectory.open(resume)
        except (FileNotFoundError, ValueError) as e:
            _fail(str(e))
        out = run_dir.path
    else:
        if args.case is None or args.out is None:
            _fail("run needs CASE and --out DIR (or --resume OUTDIR)")
        try:
            case = load_case(args.case, **_overrides(args))
            case.build()  # geometry errors are input errors: found before anything is written
        except CaseError as e:
            _fail(str(e))
        if args.cmd == "validate" and not case["outputs"]["data"]:
            _fail(f"case {case.name!r} lists no data to validate against ([outputs] data in "
                  f"{case.path})")
        out = pathlib.Path(args.out)
        try:
            check_output_dir(out, force=args.force)
        except FileExistsError as e:
            _fail(str(e))
        run_dir = RunDirectory(out, force=args.force)

    try:
        result = simulate(case, progress=not args.quiet, raise_on_stop=False, run_dir=run_dir,
                          resume=resume is not None)
    except KeyboardInterrupt:
        _fail(f"interrupted; the last complete frame is kept: continue with "
              f"`jisph run --resume {out}`", 130)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    summary = write_outputs(result, out)
    print(summary_line(summary))
    if result.error is not None:
        _fail(f"{result.error}; outputs up to t = {result.t[-1]:.4g} s are in {out}", 3)
    return 0


def _parse_vary(items):
    """``name=start:stop:count`` (a linspace) or ``name=v1,v2,...`` per Params field."""

    axes = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        key = key.strip().removeprefix("physics.")
        try:
            if ":" in raw:
                a, b, n = raw.split(":")
                if int(n) < 1:
                    raise ValueError
                axes[key] = np.linspace(float(a), float(b), int(n))
            else:
                axes[key] = np.array([float(v) for v in raw.split(",")])
        except ValueError:
            _fail(f"--vary {item!r}: expected name=start:stop:count or name=v1,v2,...")
        if not sep:
            _fail(f"--vary {item!r}: expected name=start:stop:count")
    if not axes:
        _fail("sweep needs at least one --vary, e.g. --vary beta=0.90:0.98:9")
    return axes


def _sweep(args):

    axes = _parse_vary(args.vary)
    try:
        case = load_case(args.case, **_overrides(args))
        scene = case.build()
        batch = params_grid(scene.params, **axes)
    except (CaseError, ValueError, TypeError) as e:
        _fail(str(e))
    out = pathlib.Path(args.out)
    try:
        check_output_dir(out, force=args.force)
    except FileExistsError as e:
        _fail(str(e))
    res = simulate_batch(scene, batch, case.t_end, chunk_steps=case["run"]["chunk_steps"])
    o = case["outputs"]
    stations = np.asarray(o["gauges"], float) * o["length_scale"]
    pts = grid_points(**axes)
    cols = {k: np.array([p[k] for p in pts]) for k in axes}
    levels, fronts = [], []
    for i in range(res.n):
        st = res.member(i)
        pos, kind, act = (np.asarray(a) for a in (st.position, st.kind, st.active))
        levels.append(measure_level(pos, kind, act, stations, case.dr, scene.info["bed"]))
        live = (kind == 0) & act
        fronts.append(pos[live, 0].max() + 0.5 * case.dr if live.any() else np.nan)
    levels = np.asarray(levels).reshape(res.n, len(stations))
    cols["t_reached_s"] = np.asarray(res.states.time, float)
    cols["steps"] = res.steps()
    cols["ok"] = res.ok
    cols["front_m"] = np.asarray(fronts)
    for k, xs in enumerate(stations):
        cols[f"level_x{xs:+.4f}_m"] = levels[:, k]
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "sweep.csv", cols, [f"jisph sweep of {case.name} ({case.path.name}), dr = "
                                         f"{case.dr} m, t_end = {case.t_end} s, one compile for "
                                         f"{res.n} members ({res.trace_count} trace(s))",
                                         "levels at the case's gauges at the end time"])
    print(res.summary())
    print(f"{res.n} members in {res.wall_time:.1f} s -> {out / 'sweep.csv'}")
    return 0 if res.ok.all() else 3


def _calibrate(args):

    names = [n.strip().removeprefix("physics.") for n in args.fit.split(",") if n.strip()]
    try:
        cases = [load_case(c, **_overrides(args)) for c in args.case]
        scenes = [c.build() for c in cases]

        datas = [case_data_points(c) for c in cases]
        case, scene = cases[0], scenes[0]
        data = {k: np.concatenate([d[k] for d in datas]) for k in datas[0]}
        experiment = np.concatenate([np.full(len(d["t"]), i) for i, d in enumerate(datas)])
        # held-out points stay in the rollout (their levels come with every evaluation) with
        # weight 0: they add nothing to the loss, its gradient or the Jacobian
        held = holdout_mask(args.holdout or [], data["t"], data["x"])
        weights = (~held).astype(float) if held.any() else None
        kw = {} if args.dt_max is None else dict(dt_max=args.dt_max)
        if args.optimizer not in ("gauss-newton", "adam"):
            raise ValueError(f"--optimizer {args.optimizer!r}; allowed: gauss-newton, adam")
        if not args.steps >= 1:
            raise ValueError(f"--steps {args.steps}: allowed an integer >= 1")
        if args.secant_scheme is not None and args.secant is None:
            raise ValueError(f"--secant-scheme {args.secant_scheme} needs --secant STEP (the "
                             "secant's step in θ, e.g. 0.5)")
        out = pathlib.Path(args.out)
        check_output_dir(out, force=args.force)
        # several cases: one joint objective through the batched rollout (`_rollout.BatchRollout`)
        obj = Objective(scenes if len(scenes) > 1 else scene,
                        datas if len(scenes) > 1 else data, scene.params, names,
                        checkpoint=args.checkpoint, weights=weights, rollout_kwargs=kw,
                        secant_step=args.secant, secant=args.secant_scheme or "forward")
    except (CaseError, ValueError, FileExistsError) as e:
        _fail(str(e))

    try:
        res = obj.calibrate("gauss-newton" if args.optimizer == "gauss-newton" else None,
                            steps=args.steps, progress=not args.quiet,
                            learning_rate=args.learning_rate)
        ident = obj.identifiability(res)
    except RolloutError as e:
        _fail(f"the rollout failed: {e}", 3)
    out.mkdir(parents=True, exist_ok=True)
    start = {n: float(getattr(scene.params, n)) for n in names}
    label = "+".join(c.name for c in cases)
    summary = dict(case=label, case_file=str(case.path), dr=case.dr, t_end=case.t_end,
                   experiments=[dict(case=c.name, case_file=str(c.path), t_end=c.t_end,
                                     points=int(len(d["t"]))) for c, d in zip(cases, datas)],
                   parameters=names, optimizer=args.optimizer, start=start,
                   jacobian=("forward mode" if args.secant is None
                             else f"{args.secant_scheme or 'forward'} secant over "
                                  f"{args.secant:g} in theta"),
                   calibrated=res.values, misfit_before_m=res.misfit_before,
                   misfit_after_m=res.misfit_after, evaluations=res.evaluations,
                   rollout_steps=res.n_steps, points=int(len(data["t"])),
                   loss_history_m2=np.asarray(res.loss_history).tolist(),
                   value_history={k: np.asarray(v).tolist() for k, v in
                                  res.value_history.items()},
                   wall_s=round(res.wall_time, 2))
    split = dict(spec=list(args.holdout or []))
    for key, sel in (("fit", ~held), ("held_out", held)):
        before, after = (misfit_summary(lv[sel], data["level"][sel], data["bed"][sel])
                         for lv in (res.levels_before, res.levels_after))
        split[key] = None if not sel.any() else dict(
            points=before["points"], rms_before_m=before["rms_m"], rms_after_m=after["rms_m"],
            eq22_mean_before=before["eq22_mean"], eq22_mean_after=after["eq22_mean"],
            eq22_max_before=before["eq22_max"], eq22_max_after=after["eq22_max"])
    summary.update(fit_points=int(np.count_nonzero(~held)), holdout=split,
                   identifiability=ident)
    atomic_write_text(out / "calibration.json", json.dumps(_plain(summary), indent=2))
    sensors = np.isfinite(data["y"])
    columns = dict(experiment=experiment, t_s=data["t"], x_m=data["x"])
    if sensors.any():  # pressure sensors: their height, and levels that are piezometric
        columns["sensor_y_m"] = data["y"]
    write_csv(out / "calibration.csv",
              dict(columns, measured_m=data["level"], before_m=res.levels_before,
                   after_m=res.levels_after, holdout=held.astype(int)),
              [f"jisph calibrate {label}: {', '.join(names)} by {args.optimizer}; "
               f"smooth level (area per length) at the measured points"
               + ("; at a pressure sensor (sensor_y_m given) its piezometric level "
                  "y + p/(rho0 g), p the kernel mean of the fluid's pressure within 2h"
                  if sensors.any() else ""),
               "experiment: " + ", ".join(f"{i} = {c.name}" for i, c in enumerate(cases)),
               "holdout: 1 = held out of the fit ("
               + (", ".join(args.holdout) if args.holdout else "no --holdout") + "), 0 = fitted",
               "sources: " + ", ".join(sorted(set(data["source"].tolist())))],
              {k: "m" if k != "t_s" else "s" for k in columns if k != "experiment"}
              | {"measured_m": "m", "before_m": "m", "after_m": "m"})
    vals = ", ".join(f"{k} {start[k]:.6g} -> {v:.6g}" for k, v in res.values.items())
    print(f"{label}: {vals}; RMS misfit {1e3 * res.misfit_before:.2f} -> "
          f"{1e3 * res.misfit_after:.2f} mm over the {np.count_nonzero(~held)} fitted "
          f"{_points(np.count_nonzero(~held))} "
          f"({res.evaluations} rollouts of {res.n_steps} steps, {res.wall_time:.0f} s) -> {out}")
    for key, what in (("fit", "fitted"), ("held_out", "held out")):
        e = split[key]
        if e is not None:
            print(f"  {what:8s} {e['points']:4d} {_points(e['points'])}: RMS "
                  f"{1e3 * e['rms_before_m']:.2f} -> "
                  f"{1e3 * e['rms_after_m']:.2f} mm, eq. (22) mean "
                  f"{100 * e['eq22_mean_before']:.1f} -> {100 * e['eq22_mean_after']:.1f} %")
    print("\n".join(_identifiability_lines(ident)))
    return 0


def _points(n) -> str:
    return "point" if int(n) == 1 else "points"


def _plain(v):
    """JSON-ready: arrays as lists, numpy scalars as Python numbers, inf and nan as null."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer, int)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    return v


def _identifiability_lines(ident) -> list:
    """The identifiability report as a short table: the eigen-directions of JᵀJ (in relative
    changes d ln v where every value is non-zero, else in the optimiser's θ), what the data
    fix each to, the condition number, the standard errors and the correlations."""
    lines = []
    for key, what in (("start", "the start"), ("calibrated", "the calibrated values")):
        rep = ident[key]
        rel = rep["relative"] is not None
        r = rep["relative"] if rel else rep["theta"]
        names, vals, se = r["names"], rep["values"], rep["standard_errors"]
        ses = ", ".join(f"{n} = {vals[n]:.4g} ± {se[n]:.2g}" for n in names)
        corr = "; ".join(f"{names[i]},{names[j]} {r['correlation'][i][j]:+.3f}"
                         for i in range(len(names)) for j in range(i + 1, len(names)))
        unit = "d ln(value)" if rel else "theta (optimiser)"
        head = (f"identifiability at {what} ({r['points']} fitted {_points(r['points'])}, "
                f"residual σ = "
                f"{1e3 * r['sigma']:.2f} mm, condition number of JᵀJ in {unit} "
                f"{r['condition_number']:.3g}" + (", RANK DEFICIENT" if r["rank_deficient"]
                                                 else "") + ")")
        if key == "start":  # one line; the table is the calibrated values'
            lines.append(f"{head}: {ses}" + (f"; correlation {corr}" if corr else ""))
            continue
        lines.append(head + ":")
        lines.append(f"  {'combination of ' + unit:40s}  the data fix it to ±1σ")
        for vec, err in zip(r["eigenvectors"], r["direction_errors"]):
            combo = " ".join(f"{c:+.3f} {n}" for c, n in zip(vec, names))
            fixed = ("not at all (unseen)" if math.isinf(err) else "n/a (no residual dof)"
                     if math.isnan(err) else f"{100 * err:.3g} %" if rel else f"{err:.3g}")
            lines.append(f"  {combo:40s}  {fixed}")
        lines.append(f"  {ses}" + (f"; correlation {corr}" if corr else ""))
    return lines


def _plot(args):
    out = pathlib.Path(args.outdir)
    try:
        result = load_result(out)
    except (FileNotFoundError, ValueError) as e:
        _fail(str(e))
    written = plot_result(result, out)
    if not args.no_animation:
        try:
            written.append(animate(out).name)
        except ValueError as e:  # fewer than two complete frames
            print(f"jisph: no animation: {e}", file=sys.stderr)
    print(f"{out}: " + ", ".join(written))
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="jisph", description=__doc__.splitlines()[0])
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="cmd")
    sub.add_parser("list", help="the cases with one-line descriptions")
    for name, text in (("run", "run a case and write its outputs"),
                       ("validate", "run a case and compare it with its measured data")):
        r = sub.add_parser(name, help=text)
        r.add_argument("case", nargs="?",
                       help="a case name (see `jisph list`) or a path to a .toml file")
        r.add_argument("--out", help="output directory (must be new or empty)")
        if name == "run":
            r.add_argument("--resume", metavar="OUTDIR",
                           help="continue an interrupted run from its last complete frame")
        r.add_argument("--dr", type=float, help="particle spacing (m)")
        r.add_argument("--t-end", type=float, help="simulated time (s)")
        r.add_argument("--dtype", help="float64 or float32")
        r.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override any case key, e.g. physics.beta=0.92 (repeatable)")
        r.add_argument("--force", action="store_true",
                       help="write into an existing non-empty directory")
        r.add_argument("--quiet", action="store_true", help="no progress bar")
    sw = sub.add_parser("sweep", help="run a batch of parameter values in one compile (vmap)")
    sw.add_argument("case")
    sw.add_argument("--vary", action="append", metavar="NAME=A:B:N",
                    help="a Params field over a linspace (or NAME=v1,v2); repeatable: grid")
    sw.add_argument("--out", required=True)
    sw.add_argument("--dr", type=float)
    sw.add_argument("--t-end", type=float)
    sw.add_argument("--dtype")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE")
    sw.add_argument("--force", action="store_true")
    ca = sub.add_parser("calibrate", help="fit Params fields (beta, mu, gate_speed, ...) by "
                        "gradient to the case's "
                        "measured levels; several cases (same solver settings and dr) are "
                        "calibrated jointly, one batched rollout")
    ca.add_argument("case", nargs="+")
    ca.add_argument("--out", required=True)
    ca.add_argument("--fit", default="beta,mu", help="comma-separated Params fields")
    ca.add_argument("--holdout", action="append", metavar="SPEC",
                    help="points held out of the fit and reported apart: t=T1,T2 (snapshot "
                    "times in the data), t>T or t<T, x=X1,X2 (stations in the data), x>X or "
                    "x<X; repeatable (union)")
    ca.add_argument("--optimizer", default="gauss-newton", help="gauss-newton or adam")
    ca.add_argument("--steps", type=int, default=8, help="iterations")
    ca.add_argument("--learning-rate", type=float, default=0.1, help="for adam")
    ca.add_argument("--checkpoint", default="sqrt", help="none, step or sqrt (reverse mode)")
    ca.add_argument("--dt-max", type=float, help="fixed step of the rollout (s)")
    ca.add_argument("--secant", type=float, metavar="STEP",
                    help="Gauss-Newton's Jacobian as a secant over STEP in the unconstrained "
                         "parameter (0.5: a 65 %% change of a positive one) instead of forward "
                         "mode; for long rollouts whose tangents grow (docs/decisions.md D16)")
    ca.add_argument("--secant-scheme", choices=("forward", "central"),
                    help="forward: (r(θ+h) − r(θ))/h, one rollout per parameter; central: "
                         "(r(θ+h) − r(θ−h))/2h, two, for losses rough below the step (D16)")
    ca.add_argument("--dr", type=float)
    ca.add_argument("--t-end", type=float)
    ca.add_argument("--dtype")
    ca.add_argument("--set", action="append", metavar="KEY=VALUE")
    ca.add_argument("--force", action="store_true")
    ca.add_argument("--quiet", action="store_true")
    pl = sub.add_parser("plot", help="redraw the plots (and an animation) of a run directory")
    pl.add_argument("outdir")
    pl.add_argument("--no-animation", action="store_true")
    args = ap.parse_args(argv)
    if args.version:
        print(__version__)
        return 0
    if args.cmd == "list":
        try:
            cases = available_cases()
        except CaseError as e:
            _fail(str(e))
        try:
            for k, v in cases.items():
                print(f"{k:22s} {v}")
            sys.stdout.flush()
        except BrokenPipeError:  # `jisph list | head`: the reader has gone, nothing is lost
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    if args.cmd in ("run", "validate"):
        return _run(args)
    if args.cmd == "sweep":
        return _sweep(args)
    if args.cmd == "plot":
        return _plot(args)
    if args.cmd == "calibrate":
        return _calibrate(args)
    ap.print_help()
    return 2


if __name__ == "__main__":
    sys.exit(main())
