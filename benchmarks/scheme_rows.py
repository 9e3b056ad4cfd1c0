"""Validation rows of the schemes side by side: each case run with the default scheme ("flood")
and with the paper's ("farmani2019", with its β = 0.94), eq. (22) against the case's data.

    python -m benchmarks.scheme_rows CASE [--set key=value ...] [--scheme farmani2019]
    python -m benchmarks.scheme_rows --table benchmarks/results/scheme_rows.jsonl

One run per call (runs are long; a shell loop runs the list of docs/validation.md); each
appends one JSON line to benchmarks/results/scheme_rows.jsonl: steps, wall time (compilation
included) and wall time per simulated second, particles lost, bed-guard corrections, rejected
steps, the stop if any, and mean / max / points per data set. `--table` prints the Markdown
table of docs/validation.md from those lines.
"""

from __future__ import annotations

import argparse
import ast
import json
import pathlib
import time
import warnings

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "scheme_rows.jsonl"
PAPER = {"scheme.name": "farmani2019", "physics.beta": 0.94}


def run(case_name: str, overrides: dict) -> dict:
    import numpy as np

    import jisph

    case = jisph.load_case(case_name, **overrides)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            r = jisph.simulate(case)
        except jisph.SimulationError as e:  # a run that stops: its time, step and cause
            wall = time.perf_counter() - t0
            return dict(case=case_name, over=overrides, scheme=case["scheme"]["name"],
                        t=e.time, steps=e.step, wall=round(wall, 1),
                        wall_per_s=round(wall / max(e.time, 1e-12), 1), lost=None,
                        rejected=None, guarded=None, error=str(e)[:160])
    wall = time.perf_counter() - t0
    sim = r.simulation
    t = float(r.t[-1])
    row = dict(case=case_name, over=overrides, scheme=r.scene.config.scheme.describe(), t=t,
               steps=sim.steps, wall=round(wall, 1), wall_per_s=round(wall / t, 1),
               lost=sim.lost, rejected=sim.rejected,
               guarded=int(np.sum(sim.history["guarded"])),
               cg=round(float(np.mean(sim.history["cg_iterations"])), 1),
               error=None if r.error is None else str(r.error)[:200])
    for c in jisph.compare(r):
        row[c["name"]] = (round(100 * c["mean"], 2), round(100 * c["max"], 1), int(c["n"]))
    return row


def table(lines) -> str:
    rows = [json.loads(x) for x in lines if x.startswith("{")]
    out = ["| case | overrides | scheme | t (s) | steps | wall (s) | wall / sim s | lost | "
           "guarded | rejected | data: mean % (max %, points) | stopped |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        data = "; ".join(f"{k}: {v[0]} ({v[1]}, {v[2]})" for k, v in r.items()
                         if k.endswith(".csv"))
        over = ", ".join(f"{k}={v}" for k, v in r["over"].items() if k not in PAPER)
        stop = (r["error"] or "no")[:90]
        out.append(f"| {r['case']} | {over or '—'} | {r['scheme']} | {r['t']:g} | {r['steps']} "
                   f"| {r['wall']} | {r['wall_per_s']} | {r['lost']} | {r['guarded']} | "
                   f"{r['rejected']} | {data or '—'} | {stop} |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", nargs="?")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--scheme", choices=("flood", "farmani2019"), default="flood")
    ap.add_argument("--table", type=pathlib.Path)
    ap.add_argument("--out", type=pathlib.Path, default=OUT,
                    help=f"the JSON lines file to append to (default {OUT.relative_to(ROOT)})")
    args = ap.parse_args(argv)
    if args.table:
        print(table(args.table.read_text().splitlines()))
        return
    over = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        over[k] = ast.literal_eval(v)
    if args.scheme == "farmani2019":
        over.update(PAPER)
    row = run(args.case, over)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as fh:
        fh.write(json.dumps(row) + "\n")
    print(json.dumps(row))


if __name__ == "__main__":
    main()
