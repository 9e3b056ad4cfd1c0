"""Helpers shared by the benchmarks: the machine's CPU model, a tree's commit, repeated
timings, and running another tree's jisph with its own case files."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import time

# This venv's editable install maps the package data `jisph.cases` to this checkout's cases/
# (its import finder is on sys.meta_path): another tree run with PYTHONPATH would import its
# own jisph but read this checkout's case files, whose keys an old tree may not know. The
# prelude drops that finder, so the tree's jisph finds its own cases/ (`_data._cases_dir`).
OWN_TREE = ('import sys; sys.meta_path = [f for f in sys.meta_path '
            'if "editable" not in getattr(f, "__module__", "")]\n')


def tree_env(tree: pathlib.Path) -> dict:
    """The environment that imports `tree`'s jisph first."""
    return dict(os.environ, PYTHONPATH=str(tree))


def tree_code(code: str) -> list:
    """argv of ``python -c code`` with the OWN_TREE prelude (use with `tree_env`)."""
    return [sys.executable, "-c", OWN_TREE + code]


def tree_module(module: str, *args: str) -> list:
    """argv of ``python -m module args`` with the OWN_TREE prelude (use with `tree_env`)."""
    return tree_code(f"import runpy; sys.argv = {[module, *args]!r}\n"
                     f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)")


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
