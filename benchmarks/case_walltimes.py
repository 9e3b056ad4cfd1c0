"""Wall time per simulated second of every case, an old commit against this tree, alternated.

    git worktree add /tmp/old 6b17499
    python -m benchmarks.case_walltimes --old /tmp/old [--rounds 2] [--only CASE ...]

For each case, in rounds, the old tree and this one run one after the other, each in its own
process (``PYTHONPATH`` = the tree): the case file of that tree at its own resolution, built,
advanced to 0.01 s (compilation, not timed), then advanced over the case's window (timed). The
windows are shorter than the cases' t_end for the slow cases (the old per-case schemes take up
to 2800 s of wall time per simulated second), so a window's rate is that of the early flow
(the dam-break collapse and the first run-out), the same window for both trees. Writes
benchmarks/results/case_walltimes.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import time

from ._common import commit_of, tree_code, tree_env

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "case_walltimes.json"
# simulated time at the end of the timed window (s); it starts at 0.01 s
WINDOWS = {
    "still_tank": 1.0,
    "martin_moyce_1952": 0.5,
    "buchner_2002": 1.0,
    "ozmen_cagatay_2014": 2.0,
    "koshizuka_1995": 0.05,
    "stoker_1957": 0.3,
    "spheric_test5": 0.12,
    "soares_frazao_2002": 0.15,
    "cadam_bump": 1.5,
}

WORKER = r"""
import json, sys, time, warnings
import jisph
name, t_end = sys.argv[1], float(sys.argv[2])
warnings.simplefilter("ignore")
scene = jisph.load_case(name).build()
if hasattr(jisph.Simulation, "from_scene"):
    sim = jisph.Simulation.from_scene(scene)
else:  # older commits
    sim = jisph.Simulation(scene.config, scene.spec, scene.state, scene.params)
sim.advance(0.01)
s0 = sim.steps
t0 = time.perf_counter()
sim.advance(t_end)
wall = time.perf_counter() - t0
print("ROW " + json.dumps(dict(steps=int(sim.steps - s0), wall=wall, t=float(t_end) - 0.01,
                               n=int(sim.state.position.shape[0]))))
"""


def run_one(tree: pathlib.Path, case: str, t_end: float) -> dict:
    p = subprocess.run(tree_code(WORKER) + [case, str(t_end)], cwd=tree, env=tree_env(tree),
                       capture_output=True, text=True)
    rows = [x for x in p.stdout.splitlines() if x.startswith("ROW ")]
    if p.returncode or not rows:
        return dict(error=(p.stderr or p.stdout).strip().splitlines()[-1:])
    row = json.loads(rows[-1][4:])
    row["wall_per_s"] = row["wall"] / row["t"]
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, type=pathlib.Path, help="worktree of the old commit")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args(argv)
    old = args.old.resolve()
    old_commit, new_commit = commit_of(old), commit_of(ROOT)
    cases = args.only or list(WINDOWS)
    result = dict(old=old_commit, new=new_commit, machine=f"{platform.node()}, "
                  f"{os.cpu_count()} cores", started=time.strftime("%Y-%m-%d %H:%M UTC",
                                                                  time.gmtime()),
                  windows={c: WINDOWS[c] for c in cases}, runs={})
    for case in cases:
        runs = result["runs"].setdefault(case, {"old": [], "new": []})
        for r in range(args.rounds):
            for label, tree in (("old", old), ("new", ROOT)):
                row = run_one(tree, case, WINDOWS[case])
                runs[label].append(row)
                print(case, label, r, json.dumps(row), flush=True)
        ok = [min(x["wall_per_s"] for x in runs[k] if "wall" in x) if
              all("wall" in x for x in runs[k]) else None for k in ("old", "new")]
        runs["ratio_old_over_new_best"] = ok[0] / ok[1] if None not in ok else None
        OUT.write_text(json.dumps(result, indent=1))
    print(table(result))


def table(result) -> str:
    lines = [f"| case | window (s) | {result['old']} s per sim s (steps) | {result['new']} s per "
             "sim s (steps) | old / new |", "|---|---|---|---|---|"]
    for case, runs in result["runs"].items():
        cell = {}
        for k in ("old", "new"):
            cell[k] = ", ".join(f"{x['wall_per_s']:.1f} ({x['steps']})" if "wall" in x
                                else "failed" for x in runs[k])
        ratio = runs.get("ratio_old_over_new_best")
        lines.append(f"| {case} | 0.01-{result['windows'][case]} | {cell['old']} | "
                     f"{cell['new']} | {'—' if ratio is None else f'{ratio:.2f}×'} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
