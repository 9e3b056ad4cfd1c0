"""Do two commits compute the same thing? The first steps of three scenes, run by each tree.

    git worktree add /tmp/old COMMIT
    python -m benchmarks.same_steps --old /tmp/old [--steps 100]

Runs the hump (h0/10), Martin & Moyce (a/dr = 10) and SPHERIC Test 5 (dr = 9.5 mm) for at
least `--steps` steps (whole chunks of 25), float64, once with this tree's `jisph` and once with
the old tree's (each in its own process, `PYTHONPATH` first), and compares the final positions
(up to particle order: matched by their initial index, which both trees keep), pressures, steps
and CG iterations per step. Issue 30 asks for 1e-10 after 100 steps for a change that is meant
to leave the results alone. Writes benchmarks/results/same_steps.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENES = [("ozmen_cagatay_2014", {}), ("martin_moyce_1952", {}), ("spheric_test5", {"dr": 0.0095})]

_RUN = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import jisph
out, steps = sys.argv[1], int(sys.argv[2])
res = {"module": jisph.__file__}
for case, kw in %r:
    sim = jisph.Simulation.from_scene(jisph.load_case(case, **kw).build(), chunk_steps=25)
    while sim.steps < steps:
        sim.advance(float(sim.state.time) + 0.999 * 25 * float(sim.state.dt))
    res[case + "/x"] = np.asarray(sim.state.position)
    res[case + "/p"] = np.asarray(sim.state.pressure)
    res[case + "/cg"] = np.asarray(sim.history["cg_iterations"])
np.savez(out, **res)
""" % (SCENES,)


def run_tree(tree: pathlib.Path, steps: int, out: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    subprocess.run([sys.executable, "-c", _RUN, out, str(steps)], env=env, check=True,
                   cwd=tempfile.gettempdir(), stderr=subprocess.DEVNULL)
    return dict(np.load(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, type=pathlib.Path, help="worktree of the old commit")
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        new = run_tree(ROOT, args.steps, f"{tmp}/new.npz")
        old = run_tree(args.old.resolve(), args.steps, f"{tmp}/old.npz")
    rows = {}
    for case, _ in SCENES:
        xn, xo = new[case + "/x"], old[case + "/x"]
        pn, po = new[case + "/p"], old[case + "/p"]
        cn, co = new[case + "/cg"], old[case + "/cg"]
        rows[case] = dict(
            steps=[int(len(cn)), int(len(co))],
            max_position_difference_m=float(np.abs(xn - xo).max()),
            max_pressure_difference_over_max=float(np.abs(pn - po).max() / np.abs(po).max()),
            same_cg_iterations=bool(np.array_equal(cn, co)))
        print(case, rows[case], flush=True)
    out = ROOT / "benchmarks" / "results" / "same_steps.json"
    out.write_text(json.dumps(dict(old=str(args.old), new=str(new["module"]), rows=rows),
                              indent=2))


if __name__ == "__main__":
    main()
