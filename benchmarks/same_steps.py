"""Do two commits compute the same thing? The first steps of three scenes, run by each tree.

    git worktree add /tmp/old COMMIT
    python -m benchmarks.same_steps --old /tmp/old [--new TREE] [--steps 100] [--out FILE]

Runs the hump (h0/10), Martin & Moyce (a/dr = 10) and SPHERIC Test 5 (dr = 9.5 mm) for at
least `--steps` steps (whole chunks of 25), float64, once with this tree's `jisph` and once with
the old tree's (each in its own process, `PYTHONPATH` first), and compares the final positions
(up to particle order: matched by their initial index, which both trees keep), pressures, steps
and CG iterations per step; and a calibration gradient: the loss of SPHERIC Test 5's first
0.05 s against levels at three stations and its gradient in β and μ (`Objective.evaluate`,
reverse mode through the rollout and the CG adjoint). Issue 30 asks for 1e-10 after 100 steps
and issue 29 for 1e-12 after 200 steps for a change that is meant to leave the results alone.
`--new` compares two other trees (e.g. the commits on either side of a refactoring). Writes
benchmarks/results/same_steps.json (or `--out`).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import tempfile

import numpy as np

from ._common import commit_of, tree_code, tree_env

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENES = [("ozmen_cagatay_2014", {}), ("martin_moyce_1952", {}), ("spheric_test5", {"dr": 0.0095})]

_RUN = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import jisph
out, steps = sys.argv[1], int(sys.argv[2])
res = {"module": jisph.__file__}
from jisph import _cases  # CASES_DIR: its own since 6b17499, from _data since fd97424
assert str(_cases.CASES_DIR).startswith(sys.argv[3]), (_cases.CASES_DIR, sys.argv[3])
for case, kw in %r:
    scene = jisph.load_case(case, **kw).build()
    if hasattr(jisph.Simulation, "from_scene"):
        sim = jisph.Simulation.from_scene(scene, chunk_steps=25)
    else:  # before 4dbcb34
        sim = scene.simulation(chunk_steps=25)
    while sim.steps < steps:
        sim.advance(float(sim.state.time) + 0.999 * 25 * float(sim.state.dt))
    res[case + "/x"] = np.asarray(sim.state.position)
    res[case + "/p"] = np.asarray(sim.state.pressure)
    res[case + "/cg"] = np.asarray(sim.history["cg_iterations"])
scene = jisph.load_case("spheric_test5", dr=0.0095).build()
t = np.array([0.03, 0.04, 0.05, 0.03, 0.04, 0.05])
x = np.array([0.3, 0.3, 0.3, 0.5, 0.5, 0.5])
obj = jisph.Objective(scene, (t, x, np.full(6, 0.1)), parameters=("beta", "mu"))
loss, grad, _, _ = obj.evaluate({"beta": 0.9, "mu": 2e-3})
res["gradient/loss"] = np.asarray(float(loss))
res["gradient/grad"] = np.asarray([float(grad["beta"]), float(grad["mu"])])
np.savez(out, **res)
""" % (SCENES,)


def run_tree(tree: pathlib.Path, steps: int, out: str) -> dict:
    p = subprocess.run(tree_code(_RUN) + [out, str(steps), str(tree)], env=tree_env(tree),
                       cwd=tempfile.gettempdir(), stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{tree}: the run failed:\n{p.stderr[-3000:]}")
    return dict(np.load(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, type=pathlib.Path, help="worktree of the old commit")
    ap.add_argument("--new", type=pathlib.Path, default=ROOT, help="the other tree (this one)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", type=pathlib.Path,
                    default=ROOT / "benchmarks" / "results" / "same_steps.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        new = run_tree(args.new.resolve(), args.steps, f"{tmp}/new.npz")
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
    gn, go = new["gradient/grad"], old["gradient/grad"]
    rows["gradient"] = dict(
        loss=[float(new["gradient/loss"]), float(old["gradient/loss"])],
        loss_relative_difference=float(abs(new["gradient/loss"] - old["gradient/loss"])
                                       / abs(old["gradient/loss"])),
        grad_beta_mu=[gn.tolist(), go.tolist()],
        grad_relative_difference=(np.abs(gn - go) / np.abs(go)).tolist())
    print("gradient", rows["gradient"], flush=True)
    args.out.write_text(json.dumps(dict(old=commit_of(args.old), new=commit_of(args.new),
                                        steps=args.steps, rows=rows), indent=2) + "\n")


if __name__ == "__main__":
    main()
