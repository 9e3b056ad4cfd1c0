"""The folded PPE mat-vec (decisions.md D13) against the unfolded one, on one captured system.

    python -m benchmarks.investigations.folded_matvec [SIZES ...]   (default 5000 17000)

For a column collapse of about SIZE particles (float64, 0.1 s in), the system that the next
step solves is captured; the same system's mat-vec is timed folded (`PPESystem.fold`, as the
step builds it) and with the fold removed, each 50 times inside one compiled loop, the two
alternated over 21 rounds in one process; the median of the per-round ratios is reported.
Writes benchmarks/results/folded_matvec.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
from jax import lax

OUT = pathlib.Path(__file__).resolve().parents[1] / "results" / "folded_matvec.json"
LOOP, ROUNDS = 50, 21


def capture(n_particles: int):
    """The folded `PPESystem` of the next step of a column collapse, 0.1 s in."""
    import jisph
    from jisph import _pressure

    dr = math.sqrt(2.0 / (0.75 * n_particles))
    scene = jisph.column_collapse(a=1.0, dr=dr, tank_length=4.0)
    sim = jisph.Simulation.from_scene(scene, chunk_steps=16)
    sim.advance(0.1)
    seen = {}

    def recording(system, b, x0):
        seen.update(system=system)
        return x0, _pressure.SolveInfo(jnp.asarray(0, jnp.int32), jnp.asarray(0.0),
                                       jnp.asarray(True))

    def captured_step(carry, params, t):
        step = jisph.make_step(scene.config, scene.spec, sim.pair_capacity, solve=recording,
                               solids=sim.solids)
        step(carry, params, t)
        return seen["system"]

    carry = (sim.state, sim.nbrs, jnp.asarray(0, jnp.int32))
    return jax.jit(captured_step)(carry, sim.params, jnp.asarray(1.0))


def looped(system):
    """`LOOP` mat-vecs inside one compiled loop, as CG applies them."""
    return jax.jit(lambda sy, x: lax.fori_loop(0, LOOP, lambda _, v: sy.matvec(v) * 1e-3 + x,
                                               x))


def median(v):
    return sorted(v)[len(v) // 2]


def main():
    jax.config.update("jax_enable_x64", True)
    sizes = [int(a) for a in sys.argv[1:]] or [5000, 17000]
    rows = {}
    for n in sizes:
        folded = capture(n)
        plain = dataclasses.replace(folded, fold_col=None, fold_w=None, fold_d=None)
        x = jnp.ones(folded.s.shape[0])
        runs = [(looped(folded), folded), (looped(plain), plain)]
        for f, sy in runs:
            jax.block_until_ready(f(sy, x))
        times = ([], [])
        for _ in range(ROUNDS):
            for (f, sy), ts in zip(runs, times):
                t0 = time.perf_counter()
                jax.block_until_ready(f(sy, x))
                ts.append((time.perf_counter() - t0) / LOOP)
        rows[int(x.shape[0])] = dict(
            folded_us=1e6 * median(times[0]), unfolded_us=1e6 * median(times[1]),
            ratio=median([a / b for a, b in zip(*times)]))
        print(int(x.shape[0]), rows[int(x.shape[0])], flush=True)
    OUT.write_text(json.dumps(dict(date=time.strftime("%Y-%m-%d %H:%M"), loop=LOOP,
                                   rounds=ROUNDS, rows=rows), indent=2))


if __name__ == "__main__":
    main()
