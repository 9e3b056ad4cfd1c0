"""Validation report: run cases against their data and write docs/validation.md.

    python -m benchmarks.validation_report [--quick] [--only CASE ...] [--no-study | --study-only]

Each entry runs `jisph.simulate` at the stated resolution and end time, writes its outputs into
docs/validation/<case>/ (CSV, plots, run.json) and a row of the report (eq. (22) mean and max
per data set, resolution, particles, steps, wall time). A resolution study of the hump case
(station levels at three spacings) is appended. Nothing here is a test: the gates are the
`slow` tests; this records the figures, with the machine they came from.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import time

import numpy as np

from benchmarks._common import cpu_model

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"

# (case, overrides, why this resolution / end time)
RUNS = [
    ("martin_moyce_1952", {}, "a/dr = 10 (the default-test resolution)"),
    ("martin_moyce_1952", {"dr": 0.0028575}, "a/dr = 20"),
    ("martin_moyce_1952", {"dr": 0.00142875},
     "a/dr = 40 (the finest of the slow convergence test)"),
    ("koshizuka_1995", {}, "L/dr = 40"),
    ("spheric_test5", {}, "tailwater/dr = 10"),
    ("ozmen_cagatay_2014", {}, "h0/dr = 10 (the README main job), the paper's 9.5 s"),
    ("soares_frazao_2002", {"dr": 0.00833, "t_end": 3.7}, "pool/dr = 3, to t = 3.7 s"),
    ("stoker_1957", {}, "tailwater/dr = 4, to t = 1.5 s (before any reflection)"),
    ("cadam_bump", {}, "reservoir/dr = 15, pool/dr = 3, the gauges' 40 s (a long run)"),
    ("buchner_2002", {}, "H/dr = 20, wall pressure at 0.2 H"),
    ("buchner_2002", {"dr": 0.015}, "H/dr = 40"),
]
QUICK = [("martin_moyce_1952", {"t_end": 0.2}, "smoke"), ]
# what rows of reports older than the run/revision columns say about themselves
OLD_RUN, OLD_REVISION = "in or before the report of c5bb33b", "β = 0.94"
# spacings (h0/5, h0/10, h0/20) and end time (s)
STUDY = ("ozmen_cagatay_2014", (0.05, 0.025, 0.0125), 2.0)


def _machine() -> str:
    return f"{platform.node()}: {os.cpu_count()} cores, {cpu_model()}"


def _revision() -> str:
    """The commit the run came from (with "+dirty" when the code had changes)."""
    import subprocess

    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.strip()
        # the report's own outputs under docs/ do not count as a change of the code
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":!docs"], cwd=ROOT, check=True, capture_output=True,
                               text=True).stdout
        return rev + ("+dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _provenance() -> dict:
    """When a run starts and from which commit (taken at its start, not after it)."""
    return dict(run_at=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                revision=_revision())


def run_one(case, over, why):
    import jisph
    from jisph._report import write_outputs

    started = _provenance()
    out = DOCS / "validation" / (case + "".join(f"_{k}{v}" for k, v in over.items()))
    r = jisph.simulate(case, raise_on_stop=False, **over)
    summary = write_outputs(r, out)
    return dict(case=case, overrides=over, why=why, dr=r.case.dr, t_end=float(r.t[-1]),
                n_particles=summary["n_particles"], n_fluid=summary["n_fluid"],
                steps=summary["steps"], wall_s=summary["wall_s"], cg_mean=summary["cg_mean"],
                stopped=summary["stopped"], comparisons=summary["comparisons"],
                lost=summary["lost_particles"], out=str(out.relative_to(ROOT)), **started)


def resolution_study():
    import jisph

    case, spacings, t_end = STUDY
    rows = []
    for dr in spacings:
        started = _provenance()
        r = jisph.simulate(case, dr=dr, t_end=t_end, raise_on_stop=False)
        rows.append(dict(dr=dr, stations=r.stations.tolist(), t=r.t.tolist(),
                         levels=r.station_levels.tolist(), wall_s=r.wall_time,
                         steps=r.simulation.steps, stopped=None if r.error is None else
                         str(r.error), **started))
    # difference between successive resolutions, per station, on the common sample times
    for a, b in zip(rows, rows[1:]):
        la, lb = np.asarray(a["levels"]), np.asarray(b["levels"])
        n = min(len(la), len(lb))
        b["diff_to_coarser_m"] = np.abs(la[:n] - lb[:n]).mean(axis=0).tolist()
    return rows


def _mm(v):
    return "—" if v != v else f"{1e3 * v:.1f}"


def _bore_section(r, c):
    """Where a wet-bed comparison's error comes from (`jisph._validate.bore_analysis`)."""
    from jisph._validate import AHEAD_DEPTHS, BORE_RISE

    b = c["bore"]
    pct = lambda v: "—" if v != v else f"{100 * v:.1f} %"  # noqa: E731 (nan -> dash)
    out = ["", f"## {r['case']}: where the error of {c['name']} comes from", "",
           f"Bore front: the furthest x where the level exceeds {1 + BORE_RISE:g} × the still "
           f"level {b['still_level']:g} m. Ahead: measured points more than {AHEAD_DEPTHS:g} "
           "still depths past the "
           "measured front, where the water is at rest; there the still level itself, compared "
           "with the data, gives the data's own error (no model can do better on those points). "
           f"Over every snapshot: {b['n_ahead']} of {c['n']} points ahead; the data's own error "
           f"there {pct(b['floor_ahead'])} (it adds {pct(b['floor_all'])} to the mean over every "
           f"point); the computed level's error {pct(b['error_ahead'])} ahead and "
           f"{pct(b['error_behind'])} behind the front. If the rest of each snapshot is digitised "
           "as well as its still water (ahead: mean |measured − still|), a model exact to the "
           "true surface scores, over every point, "
           f"{pct(b.get('floor_abs_all', math.nan))} with that error in metres and "
           f"{pct(b.get('floor_rel_all', math.nan))} with it relative "
           "(snapshots without points ahead count 0).", "",
           "| t (s) | front measured (m) | front computed (m) | lead (m) | points ahead | "
           "data's own error ahead | computed error ahead | points behind | computed error "
           "behind | still water off by (mm) | floor, mm | floor, relative |", "|---" * 12 + "|"]
    snaps = [s for s in b["snapshots"] if s["front_measured"] == s["front_measured"]
             and s["front_computed"] == s["front_computed"]]  # both fronts found (not nan)
    if len(snaps) >= 2:
        t = [s["t"] for s in snaps]
        speed = [np.polyfit(t, [s[k] for s in snaps], 1)[0]
                 for k in ("front_measured", "front_computed")]
        out[3] += (f" The front's speed (least squares over those snapshots): measured "
                   f"{speed[0]:.2f} m/s, computed {speed[1]:.2f} m/s.")
    for s in b["snapshots"]:
        out.append(f"| {s['t']:.3f} | {s['front_measured']:.3f} | {s['front_computed']:.3f} | "
                   f"{s['lead']:+.3f} | {s['n_ahead']} | {pct(s['floor_ahead'])} | "
                   f"{pct(s['error_ahead'])} | {s['n_behind']} | {pct(s['error_behind'])} | "
                   f"{_mm(s.get('abs_ahead', math.nan))} | "
                   f"{pct(s.get('floor_abs', math.nan))} | "
                   f"{pct(s.get('floor_rel', math.nan))} |")
    return out


def write_markdown(rows, study, path):
    lines = ["# Validation report", "",
             f"Generated by `python -m benchmarks.validation_report` on {_machine()}, "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. Error = eq. (22) "
             "|computed − measured| / measured per point; outputs of each run in the linked "
             "folder. Rows kept from an earlier report (`--only`) say when and from which "
             "commit they ran.", "",
             "| case | resolution | particles (fluid) | t (s) | steps | wall (s) | CG mean | "
             "data | points | mean | max | stopped | run |", "|---" * 13 + "|"]
    for r in rows:
        cmps = r["comparisons"] or [dict(name="(none)", n=0, mean=float("nan"),
                                         max=float("nan"))]
        for c in cmps:
            lines.append(
                f"| [{r['case']}]({pathlib.Path(r['out']).relative_to('docs')}) | dr = "
                f"{r['dr']:g} m, {r['why']} | {r['n_particles']} ({r['n_fluid']}) | "
                f"{r['t_end']:.3g} | {r['steps']} | {r['wall_s']:.0f} | {r['cg_mean']:.0f} | "
                f"{c['name']} | {c['n']} | {100 * c['mean']:.1f} % | {100 * c['max']:.1f} % | "
                f"{r['stopped'] or 'no'} | {r.get('run_at', OLD_RUN)}, "
                f"{r.get('revision', OLD_REVISION)} |")
    for r in rows:
        for c in r["comparisons"] or []:
            if "bore" in c:
                lines += _bore_section(r, c)
    if study:
        lines += ["", f"## Resolution study: {STUDY[0]} to t = {STUDY[2]} s", "",
                  "Mean absolute difference of the station levels to the next coarser "
                  "spacing (m), over the common sample times. Run "
                  f"{study[0].get('run_at', OLD_RUN)}, "
                  f"{study[0].get('revision', OLD_REVISION)}:", "",
                  "| dr (m) | wall (s) | steps | " + " | ".join(
                      f"x = {x:+.2f} m" for x in study[0]["stations"]) + " |",
                  "|---" * (3 + len(study[0]["stations"])) + "|"]
        for s in study:
            d = s.get("diff_to_coarser_m")
            cells = " | ".join(f"{v:.4f}" for v in d) if d else " | ".join(
                "—" for _ in s["stations"])
            lines.append(f"| {s['dr']:g} | {s['wall_s']:.0f} | {s['steps']} | {cells} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one short run (smoke check)")
    ap.add_argument("--only", nargs="*", help="run only these cases")
    ap.add_argument("--no-study", action="store_true", help="skip the resolution study")
    ap.add_argument("--study-only", action="store_true",
                    help="rerun only the resolution study, keeping the rows of the last report")
    args = ap.parse_args(argv)
    if args.study_only and (args.only is not None or args.no_study or args.quick):
        ap.error("--study-only reruns the resolution study alone: it cannot be combined with "
                 "--only, --no-study or --quick")
    runs = QUICK if args.quick else RUNS
    if args.study_only:
        args.only = []
    if args.only is not None:
        runs = [r for r in runs if r[0] in args.only]
    rows, study_old = [], None
    old = DOCS / "validation.json"
    if args.only is not None and old.exists():  # keep the other rows of the last report
        prev = json.loads(old.read_text())
        rows = [r for r in prev["runs"] if r["case"] not in args.only]
        study_old = prev.get("study")
    for case, over, why in runs:
        t0 = time.perf_counter()
        rows.append(run_one(case, over, why))
        print(f"{case} {over}: {time.perf_counter() - t0:.0f} s", flush=True)
        write_markdown(rows, None, DOCS / "validation.md")
    keep_study = args.quick or args.no_study or (args.only and not args.study_only)
    study = study_old if keep_study else resolution_study()
    write_markdown(rows, study, DOCS / "validation.md")
    (DOCS / "validation.json").write_text(json.dumps(dict(machine=_machine(), runs=rows,
                                                          study=study), indent=1))
    print((DOCS / "validation.md").read_text())


if __name__ == "__main__":
    main()
