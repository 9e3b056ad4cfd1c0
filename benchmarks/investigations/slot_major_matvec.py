"""The folded PPE mat-vec with slot-major tables (decisions.md D19) against the row-major form
before it and against scipy's CSR mat-vec of the same matrix, on one captured system.

    python -m benchmarks.investigations.slot_major_matvec [SIZES ...]   (default 5000 17000 64000)

For a column collapse of about SIZE particles (float64, 0.1 s in), the system that the next
step solves is captured (`folded_matvec.capture`) and folded both ways
(`PPESystem.fold(slot_major=...)`). Its mat-vec is timed three ways, 50 times inside one
compiled loop for the two JAX forms (as CG applies them) and 50 scipy calls, alternated over
21 rounds in one process: slot-major (the tables stored [K, rows] and summed slot by slot),
row-major (the same weights stored [rows, K] and summed along each row by one reduction: the
form below `SLOT_MAJOR_MIN_ROWS`), and CSR. The medians of the per-round ratios are reported.
Writes benchmarks/results/slot_major_matvec.json.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks.investigations.folded_matvec import capture, median
from benchmarks.step_costs import csr_matrices

OUT = pathlib.Path(__file__).resolve().parents[1] / "results" / "slot_major_matvec.json"
LOOP, ROUNDS = 50, 21


def with_layout(system, slot_major: bool):
    """`system`'s fold redone with the tables stored slot-major or row-major."""
    plain = dataclasses.replace(system, fold_col=None, fold_w=None, fold_d=None)
    return plain.fold(slot_major=slot_major)


def main():
    jax.config.update("jax_enable_x64", True)
    sizes = [int(a) for a in sys.argv[1:]] or [5000, 17000, 64000]
    rows = {}
    for n in sizes:
        captured = capture(n)
        sy, rm = with_layout(captured, True), with_layout(captured, False)
        assert sy.slot_major and not rm.slot_major
        x = jnp.asarray(np.random.default_rng(0).normal(size=sy.s.shape[0]))
        a_csr, _ = csr_matrices(sy, np.dtype("float64"))
        xn = np.asarray(x)
        new = np.asarray(sy.matvec(x))
        old = np.asarray(rm.matvec(x))
        ref = a_csr @ xn
        scale = np.abs(ref).max()
        loop = jax.jit(lambda s, v: lax.fori_loop(0, LOOP, lambda _, y: s.matvec(y) * 1e-3 + v, v))
        jax.block_until_ready(loop(sy, x))
        jax.block_until_ready(loop(rm, x))
        ts, tr, tc = [], [], []
        for _ in range(ROUNDS):
            t0 = time.perf_counter()
            jax.block_until_ready(loop(sy, x))
            ts.append((time.perf_counter() - t0) / LOOP)
            t0 = time.perf_counter()
            jax.block_until_ready(loop(rm, x))
            tr.append((time.perf_counter() - t0) / LOOP)
            t0 = time.perf_counter()
            for _ in range(LOOP):
                a_csr @ xn
            tc.append((time.perf_counter() - t0) / LOOP)
        row = dict(particles=int(x.shape[0]), slots=[list(c.shape) for c in sy.fold_col],
                   csr_nnz=int(a_csr.nnz),
                   slot_major_us=1e6 * median(ts), row_major_us=1e6 * median(tr),
                   csr_us=1e6 * median(tc),
                   slot_over_row=median([a / b for a, b in zip(ts, tr)]),
                   slot_over_csr=median([a / b for a, b in zip(ts, tc)]),
                   row_over_csr=median([a / b for a, b in zip(tr, tc)]),
                   max_diff_slot_row=float(np.abs(new - old).max() / scale),
                   max_diff_slot_csr=float(np.abs(new - ref).max() / scale))
        rows[str(n)] = row
        print(json.dumps(row), flush=True)
    OUT.write_text(json.dumps(dict(
        date=time.strftime("%Y-%m-%d %H:%M"), machine=platform.platform(), loop=LOOP,
        rounds=ROUNDS, jax=jax.__version__, rows=rows), indent=2) + "\n")


if __name__ == "__main__":
    main()
