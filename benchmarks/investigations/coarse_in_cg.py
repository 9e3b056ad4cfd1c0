"""The coarse level inside CG on one captured PPE (SPHERIC Test 5 at 0.1 s, case dr), by coarse
size: the coarse matrix, its factor, the preconditioner's setup, a whole CG solve, and the
coarse apply alone in a loop (decisions.md D14). One capture per size, medians of 9 calls; on
this VM the mat-vec alone varied 0.48-1.36 ms between captures of the same operator, so
single figures here carry that noise.

    python -m benchmarks.investigations.coarse_in_cg
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
from jax import lax

import jisph
from jisph import _pressure as P

from .._common import timings

K = 40  # applications per loop


def _median_ms(fn, *args):
    return 1e3 * timings(fn, *args, reps=9)[1]


def _capture(sim, config):
    """The PPE system and right-hand side of the next step of `sim` under `config`."""

    def captured_step(carry, params, t):
        seen = {}

        def recording(system, b, x0):
            seen.update(system=system, b=b)
            return jnp.zeros_like(b), P.SolveInfo(jnp.asarray(0, jnp.int32),
                                                  jnp.asarray(0.0), jnp.asarray(True))

        step = jisph.make_step(config, sim.spec, sim.pair_capacity, solve=recording,
                               solids=sim.solids)
        step(carry, params, t)
        return seen

    seen = jax.jit(captured_step)((sim.state, sim.nbrs, jnp.asarray(0, jnp.int32)), sim.params,
                                  jnp.asarray(1.0))
    return seen["system"], seen["b"]


def main():
    warnings.simplefilter("ignore")
    scene = jisph.load_case("spheric_test5").build()
    config = dataclasses.replace(scene.config, preconditioner="two_level", coarse_size=64)
    sim = jisph.Simulation(config, scene.spec, scene.state, scene.params)
    sim.advance(0.1)
    solve = P.make_cg_solve(1e-6, 1000)
    cg = jax.jit(lambda s, b: solve(s, b, jnp.zeros_like(b)))
    for n in (64, 128, 256, 512):
        cfg = dataclasses.replace(scene.config, preconditioner="two_level", coarse_size=n)
        s, b = _capture(sim, cfg)
        its = int(cg(s, b)[1].iterations)
        ac = jax.jit(lambda s: s.coarse_matrix())(s)
        low = jax.jit(lambda a: jax.scipy.linalg.cho_factor(a, lower=True)[0])(ac)
        w, agg = s.s, s.agg

        def apply(r, low, w=w, agg=agg, n=n):
            rc = jax.ops.segment_sum(w * r, agg, num_segments=n)
            return w * jax.scipy.linalg.cho_solve((low, True), rc)[agg]

        loop = jax.jit(lambda r, low: lax.fori_loop(0, K, lambda i, x: apply(x, low) * 1e-3 + x,
                                                     r))
        print(f"n = {n} (n_agg {s.n_agg}): CG {_median_ms(cg, s, b):.2f} ms in {its} "
              f"iterations, mat-vec {_median_ms(jax.jit(lambda s, x: s.matvec(x)), s, b):.3f} "
              f"ms, coarse apply alone {_median_ms(loop, b, low) / K:.4f} ms", flush=True)


if __name__ == "__main__":
    main()
