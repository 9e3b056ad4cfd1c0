"""jisph on the peer dam break, this tree against another commit's, run alternately.

    git worktree add -f --detach /tmp/old COMMIT
    python -m benchmarks.peer.tree_ab --old /tmp/old [--rounds 2] [--quick]

Issue 30 asks jisph at HEAD to be at least 3× faster per simulated second than at the commit
before the work, on `benchmarks.peer.compare`'s scene, at the same spacing and error, measured
alternately on one machine. Each round runs each tree's own `benchmarks/peer/jisph_dam_break.py`
(its own jisph and scheme, `PYTHONPATH` first) at the coarse spacing to compare's quick end
(T = 0.9) or, without `--quick`, to T = 2.4; the wall time per simulated second excludes the
compilation as in compare (`steady_s_per_sim_s`) and the front error is compare's eq. (22)
against Martin & Moyce. Writes benchmarks/results/peer_tree_ab.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import tempfile

from benchmarks._common import commit_of, tree_code, tree_env
from benchmarks.peer import compare
from jisph._data import read_csv

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "benchmarks" / "results" / "peer_tree_ab.json"


def run(tree: pathlib.Path, dx: float, tf: float, out: pathlib.Path) -> dict:
    script = tree / "benchmarks" / "peer" / "jisph_dam_break.py"
    argv = [str(script), "--dx", repr(dx), "--tf", repr(tf), "--dT", "0.1", "--out", str(out)]
    code = (f"import runpy; sys.argv = {argv!r}\n"
            f"runpy.run_path({str(script)!r}, run_name='__main__')")
    subprocess.run(tree_code(code), env=tree_env(tree), cwd=tree, check=True,
                   capture_output=True, text=True)
    return json.loads(out.read_text())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, type=pathlib.Path)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    args = ap.parse_args(argv)
    pg = compare.pg
    dx = pg.SPACINGS["coarse"]
    T_end = compare.T_END_QUICK if args.quick else compare.T_END
    data = read_csv("martin_moyce_1952_surge_front.csv", required=("series", "T", "Z"))
    tf = T_end / pg.t_scale(pg.lattice(dx)["a_eff"])
    trees = {"old": args.old.resolve(), "new": ROOT}
    rows = {k: [] for k in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.rounds):
            for k, tree in trees.items():
                out = pathlib.Path(tmp) / f"{k}{i}.json"
                r = run(tree, dx, tf, out)
                r["code"] = "jisph"
                e = compare.errors(r, data)
                row = dict(steps=r.get("steps"), wall_per_sim_s=r["steady_s_per_sim_s"],
                           wall_s=r["wall_s"], error_mean=e.get("mean"), n_points=e.get("n_points"))
                rows[k].append(row)
                print(k, json.dumps(row), flush=True)
    best = {k: min(r["wall_per_sim_s"] for r in v) for k, v in rows.items()}
    summary = dict(best_old_over_new=best["old"] / best["new"],
                   per_round=[o["wall_per_sim_s"] / n["wall_per_sim_s"]
                              for o, n in zip(rows["old"], rows["new"])])
    print(json.dumps(summary))
    args.out.write_text(json.dumps(dict(old=commit_of(trees["old"]), new=commit_of(ROOT),
                                        T_end=T_end, dx=dx, rows=rows, summary=summary),
                                   indent=1) + "\n")


if __name__ == "__main__":
    main()
