"""Helpers shared by the benchmarks: the machine's CPU model, a tree's commit and repeated
timings."""

from __future__ import annotations

import pathlib
import subprocess
import time


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ("unknown CPU" where it cannot be read)."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def commit_of(tree: pathlib.Path, dirty_paths=("jisph", "cases")) -> str:
    """The short commit of the git tree `tree`, with "+dirty" where `dirty_paths` hold
    uncommitted changes (the code a timing ran, not the docs beside it)."""
    def git(*args):
        return subprocess.run(["git", "-C", str(tree), *args], capture_output=True,
                              text=True).stdout.strip()

    dirty = git("status", "--porcelain", "--", *dirty_paths)
    return git("rev-parse", "--short", "HEAD") + ("+dirty" if dirty else "")


def timings(fn, *args, reps: int = 5) -> tuple[float, float]:
    """(best, median) wall time of ``fn(*args)`` over `reps` calls after one warm-up call,
    each waited for with ``jax.block_until_ready``."""
    import jax

    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return float(ts[0]), float(ts[len(ts) // 2])
