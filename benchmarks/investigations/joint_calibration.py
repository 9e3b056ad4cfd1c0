"""Calibration over several experiments at once (issue 7): the cost of one joint
loss-and-gradient evaluation through `BatchRollout` against evaluating each experiment's
`Objective` alone, and the cost of a joint Gauss-Newton calibration (twin data).

The series: column collapses in one tank (a = 0.05 m, a/dr = 7, tank 4a) with columns
1.0a, 1.5a, 2.0a and 2.5a high; synthetic levels at β = 0.94, μ = 0.1 Pa·s on two observation
times; start β = 0.86, μ = 1 Pa·s. For B = 2 and 4 experiments: compile time and the best of
`--reps` evaluation times (value and gradient, reverse mode) of the joint objective and of the
B single objectives evaluated one after the other (each compiled once), and one joint
Levenberg-Marquardt calibration (evaluations, recovered values, wall time).

    python -m benchmarks.investigations.joint_calibration [--reps 3]

Writes benchmarks/results/joint_calibration.json. Compare ratios from one run.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import jisph
from jisph import _calibrate as C

OUT = pathlib.Path(__file__).resolve().parent.parent / "results"
A, DR = 0.05, 0.05 / 7
RATIOS = (1.0, 2.0, 1.5, 2.5)
T_OBS = (0.02, 0.04)
KW = {"dt_max": 5e-4, "cg_rtol": 1e-10}
START = {"beta": 0.86, "mu": 1.0}


def series(b):
    scenes = [jisph.column_collapse(a=A, height_ratio=r, dr=DR, tank_length=4 * A)
              for r in RATIOS[:b]]
    x = np.arange(0.5 * DR, 4 * A, 2 * DR)
    t, xx = np.repeat(T_OBS, len(x)), np.tile(x, len(T_OBS))
    data = []
    for s in scenes:
        p = s.params.replace(beta=jnp.asarray(0.94), mu=jnp.asarray(0.1))
        y, _ = C.Rollout(s, t, xx, params=p, **KW).run(p)
        data.append((t, xx, y))
    return scenes, data


def timed(fn, reps):
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    best = min(_once(fn) for _ in range(reps))
    return first, best


def _once(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    rows = []
    for b in (2, 4):
        scenes, data = series(b)
        joint = C.Objective(scenes, data, parameters=("beta", "mu"), checkpoint="none",
                            rollout_kwargs=KW)
        singles = [C.Objective(s, d, parameters=("beta", "mu"), checkpoint="none",
                               rollout_kwargs=KW) for s, d in zip(scenes, data)]
        first_j, best_j = timed(lambda: joint.evaluate(START), args.reps)
        firsts, bests = zip(*(timed(lambda o=o: o.evaluate(START), args.reps) for o in singles))
        t0 = time.perf_counter()
        res = joint.calibrate("gauss-newton", steps=12, progress=False, start=START)
        cal = time.perf_counter() - t0
        row = dict(experiments=b, particles=[int(s.state.position.shape[0]) for s in scenes],
                   padded_particles=int(joint.rollout.state.position.shape[1]),
                   steps=joint.rollout.n_steps,
                   joint_first_s=first_j, joint_best_s=best_j,
                   singles_first_s=sum(firsts), singles_best_s=sum(bests),
                   joint_over_singles=best_j / sum(bests),
                   calibration=dict(values=res.values, evaluations=res.evaluations,
                                    wall_s=cal, misfit_before=res.misfit_before,
                                    misfit_after=res.misfit_after))
        print(json.dumps(row), flush=True)
        rows.append(row)
    meta = dict(date=time.strftime("%Y-%m-%d %H:%M"), machine=platform.platform(),
                cpus=os.cpu_count(), jax=jax.__version__, reps=args.reps,
                load_average=os.getloadavg(),
                note="one run; 2-core CPU; evaluation = loss and reverse-mode gradient")
    OUT.mkdir(exist_ok=True)
    (OUT / "joint_calibration.json").write_text(json.dumps(dict(meta=meta, results=rows),
                                                           indent=1))


if __name__ == "__main__":
    main()
