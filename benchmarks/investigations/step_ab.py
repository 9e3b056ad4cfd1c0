"""Wall time per step of a few flows, this tree against another, run alternately (D18, D19).

Martin & Moyce (a/dr = 20, to 0.15 s), the hump case at its default dr (to 1.5 s) and the
4.9k-particle dam break of `step_costs` (to 0.3 s; `--scenes column_20k`: its 17k one; `sill`:
the sill case at its own dr, to 0.3 s), skin 0.9 dr, float64; each run in its own process
after a first tenth of its time that compiles, trees taken in turn for `--rounds` rounds, so
that the machine's drift falls on both alike. Also checks that both trees end at the same
positions (their sum to the last digit).

    git worktree add -f --detach /tmp/old COMMIT
    python -m benchmarks.investigations.step_ab --old /tmp/old [--rounds 2] [--out FILE] \
        [--scenes martin_moyce_a20 hump column_5k column_20k]   (the first three by default)
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess

from .._common import commit_of, tree_code, tree_env

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "benchmarks" / "results" / "step_ab.json"

_RUN = """
import sys, json, jax
jax.config.update("jax_enable_x64", True)
import jisph
from benchmarks.neighbour_share import SCENES  # the tree's own scenes of these names
which, t = sys.argv[1], float(sys.argv[2])
# "case:NAME": a case file at its own resolution and skin (the tree's own cases/)
sc = jisph.load_case(which[5:]).build() if which.startswith("case:") else SCENES[which](0.9)[0]
sim = jisph.Simulation.from_scene(sc, chunk_steps=64)
sim.advance(0.1 * t)
s0, w0 = sim.steps, sim.wall_time
sim.advance(t)
print(json.dumps(dict(steps=sim.steps - s0, step_ms=1e3 * (sim.wall_time - w0) / (sim.steps - s0),
                      position_sum=repr(float(sim.state.position.sum())))))
"""
# label: (`benchmarks.neighbour_share.SCENES` name, simulated time timed)
SCENES = {"martin_moyce_a20": ("martin_moyce_a20", 0.15), "hump": ("hump_dr0.025", 1.5),
          "column_5k": ("column_5k", 0.3), "column_20k": ("column_20k", 0.3),
          "sill": ("case:soares_frazao_2002", 0.3)}
DEFAULT_SCENES = ("martin_moyce_a20", "hump", "column_5k")


def run(tree: pathlib.Path, scene: str) -> dict:
    name, t_end = SCENES[scene]
    out = subprocess.run(tree_code(_RUN) + [name, str(t_end)], env=tree_env(tree), cwd=tree,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, type=pathlib.Path)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("--scenes", nargs="+", choices=tuple(SCENES), default=DEFAULT_SCENES)
    args = ap.parse_args(argv)
    scenes = args.scenes
    trees = {"old": args.old.resolve(), "new": ROOT}
    res = {s: {k: [] for k in trees} for s in scenes}
    for _ in range(args.rounds):
        for s in scenes:
            for k, tree in trees.items():
                r = run(tree, s)
                res[s][k].append(r)
                print(s, k, f"{r['step_ms']:.2f} ms/step", r["position_sum"], flush=True)
    summary = {}
    for s in scenes:
        old = [r["step_ms"] for r in res[s]["old"]]
        new = [r["step_ms"] for r in res[s]["new"]]
        summary[s] = dict(old_ms=old, new_ms=new, best_ratio_old_over_new=min(old) / min(new),
                          same_positions=len({r["position_sum"] for k in trees
                                              for r in res[s][k]}) == 1)
        print(s, summary[s], flush=True)
    args.out.write_text(json.dumps(dict(old=commit_of(trees["old"]), new=commit_of(ROOT),
                                        rounds=args.rounds, runs=res, summary=summary),
                                   indent=1))
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
