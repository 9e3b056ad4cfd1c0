"""The README's main job end to end, an old commit against this tree, alternated (issue 30).

    git worktree add /tmp/old 6b17499
    python -m benchmarks.main_job --old /tmp/old [--rounds 1]

Each round runs ``python -m jisph run ozmen_cagatay_2014 --out DIR --quiet`` (the README's
command: the hump case at its default resolution to its t_end, with frames, plots and the
comparison with data) in the old tree and then in this one, each in its own process
(``PYTHONPATH`` = the tree, this venv's python, the tree's own case files: `_common.OWN_TREE`),
and times the whole command: start-up, compilation, the run, the outputs. The validation
figures are read from each run's ``run.json``. Writes benchmarks/results/main_job.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import time

from ._common import commit_of, cpu_model, tree_env, tree_module

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "main_job.json"
CASE = "ozmen_cagatay_2014"


def run_once(tree: pathlib.Path, out: pathlib.Path) -> dict:
    t0 = time.perf_counter()
    p = subprocess.run(tree_module("jisph", "run", CASE, "--out", str(out), "--quiet"),
                       cwd=tree, env=tree_env(tree), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row = dict(tree=str(tree), commit=commit_of(tree), rc=p.returncode, wall_s=round(wall, 1))
    if p.returncode != 0:
        row["stderr_tail"] = p.stderr[-2000:]
        return row
    info = json.loads((out / "run.json").read_text())
    row.update(steps=info.get("steps"), sim_wall_s=info.get("wall_s"),
               n_particles=info.get("n_particles"), lost=info.get("lost_particles"),
               comparisons=[{k: c.get(k) for k in ("name", "kind", "n", "mean", "max")}
                            for c in info.get("comparisons", [])])
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="a git worktree of the old commit")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args(argv)
    trees = {"old": pathlib.Path(args.old).resolve(), "new": ROOT}
    rows = []
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="jisph-main-job-"))
    try:
        for rnd in range(args.rounds):
            for label, tree in trees.items():
                row = dict(label=label, round=rnd, **run_once(tree, scratch / f"{label}{rnd}"))
                print(json.dumps(row), flush=True)
                rows.append(row)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    best = {k: min(r["wall_s"] for r in rows if r["label"] == k and r["rc"] == 0)
            for k in trees if any(r["label"] == k and r["rc"] == 0 for r in rows)}
    per_round = []
    for rnd in range(args.rounds):
        pair = {r["label"]: r for r in rows if r["round"] == rnd and r["rc"] == 0}
        per_round.append(round(pair["old"]["wall_s"] / pair["new"]["wall_s"], 2)
                         if len(pair) == 2 else None)
    result = dict(
        what=f"`python -m jisph run {CASE} --out DIR --quiet` end to end (start-up, "
             "compilation, run, frames, plots, comparison), old tree and new alternated, each "
             "in its own process",
        machine=dict(cpu=cpu_model(), cores=os.cpu_count(), python=platform.python_version(),
                     load_average_at_end=list(os.getloadavg())),
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        rows=rows, best_wall_s=best, old_over_new_per_round=per_round,
        old_over_new_best=(round(best["old"] / best["new"], 2) if len(best) == 2 else None))
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(f"old / new per round {per_round}, best against best "
          f"{result['old_over_new_best']}  ({best})  -> {OUT}")


if __name__ == "__main__":
    main()
