"""XLA's CPU fusion emitters against its older elemental emitters: compile and run time of one
`Simulation` chunk, and whether the results differ (decisions.md D20).

    python -m benchmarks.investigations.cpu_emitters [--rounds 3] [--sizes 10 45]

`XLA_FLAGS` is read once per process, so each measurement is a subprocess: a column collapse
(a = 0.05 m, a/dr = SIZE, tank 4a, float64) builds its 64-step chunk (32 steps from a/dr = 30),
lowers it, compiles it (timed), runs it once, then five more times (timed), and prints the sum
of the positions. The two settings alternate, `--rounds` times per size. Writes
benchmarks/results/cpu_emitters.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys

from benchmarks._common import commit_of, cpu_model

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "benchmarks" / "results" / "cpu_emitters.json"
SETTINGS = {"fusion emitters (XLA's default)": "",
            "elemental emitters (the tests')": "--xla_cpu_use_fusion_emitters=false"}

MEASURE = r"""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
import jisph
from jisph._simulate import Simulation
a_dr = float(sys.argv[1])
scene = jisph.column_collapse(a=0.05, dr=0.05 / a_dr, tank_length=0.2)
sim = Simulation.from_scene(scene, chunk_steps=64 if a_dr < 30 else 32)
f = sim._chunk()
args = (sim.state, sim.nbrs, sim.params, jnp.asarray(0.05, sim.state.time.dtype))
t0 = time.perf_counter(); low = f.lower(*args); t1 = time.perf_counter()
comp = low.compile(); t2 = time.perf_counter()
out = jax.block_until_ready(comp(*args))
runs = []
for _ in range(5):
    t3 = time.perf_counter(); out = jax.block_until_ready(comp(*args))
    runs.append(time.perf_counter() - t3)
print(json.dumps(dict(particles=int(scene.state.n), steps=sim.chunk_steps, lower_s=t1 - t0,
                      compile_s=t2 - t1, run_s=float(np.median(runs)),
                      position_sum=float(jnp.sum(out[0].position)))))
"""


def measure(a_dr: float, flags: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = subprocess.run([sys.executable, "-c", MEASURE, str(a_dr)], env=env, cwd=ROOT,
                         capture_output=True, text=True, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--sizes", type=float, nargs="+", default=[10.0, 45.0])
    args = ap.parse_args(argv)
    rows = []
    for size in args.sizes:
        for r in range(args.rounds):
            for name, flags in SETTINGS.items():
                row = dict(a_dr=size, round=r, setting=name, xla_flags=flags,
                           **measure(size, flags))
                rows.append(row)
                print(f"a/dr = {size:g} ({row['particles']} particles), round {r}, {name}: "
                      f"compile {row['compile_s']:.2f} s, {row['steps']} steps "
                      f"{row['run_s'] * 1e3:.0f} ms, positions' sum {row['position_sum']!r}")
    summary = {}
    for size in args.sizes:
        by = {n: [r for r in rows if r["a_dr"] == size and r["setting"] == n] for n in SETTINGS}
        fus, ele = (by[n] for n in SETTINGS)
        summary[f"a/dr={size:g}"] = dict(
            compile_ratio=[e["compile_s"] / f["compile_s"] for f, e in zip(fus, ele)],
            run_ratio=[e["run_s"] / f["run_s"] for f, e in zip(fus, ele)],
            same_positions=all(e["position_sum"] == f["position_sum"] for f, e in zip(fus, ele)))
        print(f"a/dr = {size:g}: elemental / fusion compile "
              f"{summary[f'a/dr={size:g}']['compile_ratio']}, run "
              f"{summary[f'a/dr={size:g}']['run_ratio']}")
    OUT.write_text(json.dumps(dict(machine=cpu_model(), python=platform.python_version(),
                                   commit=commit_of(ROOT), rows=rows, summary=summary),
                              indent=1) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
