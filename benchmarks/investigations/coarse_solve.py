"""What one application of the coarse solve costs inside a `while_loop`, by coarse size, with
the Cholesky factor computed inside the same jitted function (as in CG, where the coarse
matrix is a traced value) or baked in as a constant (decisions.md D14).

    python -m benchmarks.investigations.coarse_solve

Prints ms per `cho_solve` (the traced variant includes the factorisation spread over the
loop's 40 iterations) and per explicit-inverse mat-vec, for n = 64 ... 512.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from .._common import timings  # noqa: E402

K = 40


def _time(fn, *args):
    """Median ms per application of the loop's `K`."""
    return timings(fn, *args, reps=7)[1] / K * 1e3


def _loop(apply, x):
    def body(s):
        return apply(s[0]) * 1e-3 + s[0], s[1] + 1

    return lax.while_loop(lambda s: s[1] < K, body, (x, 0))[0]


def main():
    rng = np.random.default_rng(0)
    for n in (64, 96, 128, 192, 256, 512):
        b = rng.random((n, n))
        a = jnp.asarray(b @ b.T + n * np.eye(n))
        r = jnp.asarray(rng.random(n))
        chol_const = jax.scipy.linalg.cho_factor(a, lower=True)
        inv_const = jnp.linalg.inv(a)

        @jax.jit
        def traced(a, x):
            chol = jax.scipy.linalg.cho_factor(a, lower=True)
            return _loop(lambda v: jax.scipy.linalg.cho_solve(chol, v), x)

        @jax.jit
        def traced_inverse(a, x):
            chol = jax.scipy.linalg.cho_factor(a, lower=True)
            inv = jax.scipy.linalg.cho_solve(chol, jnp.eye(n, dtype=a.dtype))
            return _loop(lambda v: inv @ v, x)

        const = jax.jit(lambda x: _loop(lambda v: jax.scipy.linalg.cho_solve(chol_const, v), x))
        const_inv = jax.jit(lambda x: _loop(lambda v: inv_const @ v, x))
        print(f"n = {n}: cho_solve traced {_time(traced, a, r):.4f} ms, constant "
              f"{_time(const, r):.4f} ms; inverse mat-vec traced (setup included) "
              f"{_time(traced_inverse, a, r):.4f} ms, constant {_time(const_inv, r):.4f} ms",
              flush=True)


if __name__ == "__main__":
    main()
