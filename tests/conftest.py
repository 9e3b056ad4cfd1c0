"""Shared fixtures. jisph enables float64 at import; tolerances below are per dtype."""

import json
import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

# The suite is compile-bound (XLA's CPU compile is 55 % of its worker time, the chunk's compile
# alone 5.5 s per scene), so it compiles with XLA's older elemental CPU emitters instead of its
# MLIR fusion emitters: a chunk compiles 41 % faster with the same results (decisions.md D20).
# Set before jax starts its backend; the xdist workers and the CLI and notebook subprocesses
# inherit it. XLA aborts on a flag it does not know, so a jaxlib without this one (older or
# newer than the measured 0.10.2) is probed first, once, in a subprocess, and keeps its defaults.
_FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"


def _xla_flags_with(flag: str) -> str:
    """This process's XLA_FLAGS with `flag` appended."""
    return (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


def _xla_knows(flag: str) -> bool:
    env = dict(os.environ, XLA_FLAGS=_xla_flags_with(flag), JAX_PLATFORMS="cpu")
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env,
                           capture_output=True, timeout=120, check=False)
    return probe.returncode == 0


if not os.environ.get("JISPH_TEST_DEFAULT_EMITTERS") and \
        _FAST_COMPILE.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    if _xla_knows(_FAST_COMPILE):
        os.environ["XLA_FLAGS"] = _xla_flags_with(_FAST_COMPILE)
    else:  # the workers inherit the answer
        os.environ["JISPH_TEST_DEFAULT_EMITTERS"] = "1"
        print(f"tests/conftest.py: this XLA does not know {_FAST_COMPILE}; compiling with its "
              "defaults (slower)", file=sys.stderr)

import jisph  # noqa: E402

# One XLA compilation cache for the whole test session (and the CLI subprocesses it starts,
# through the environment): tests that build the same scene compile its step once. The
# directory is fresh per session, so no result of an earlier run can leak in.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ and not os.environ.get("JISPH_TEST_NO_CACHE"):
    import atexit
    import shutil
    import tempfile

    _cache = tempfile.mkdtemp(prefix="jisph-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    import jax

    jax.config.update("jax_compilation_cache_dir", _cache)

TOL = {"float64": 1e-10, "float32": 1e-4}


@pytest.fixture(scope="session")
def tank():
    """Still-water tank 1 m x 0.5 m at dr = 0.02 m (the acceptance configuration)."""
    return jisph.still_tank(length=1.0, depth=0.5, dr=0.02)


@pytest.fixture(scope="session")
def small_tank():
    """A small tank for operator tests (dense matrices fit)."""
    return jisph.still_tank(length=0.3, depth=0.2, dr=0.02)


def fluid_mask(state):
    return np.asarray(state.kind) == int(jisph.Kind.FLUID)


def sqrt_gh(depth):
    return math.sqrt(9.81 * depth)


def run_on_two_host_devices(code: str, cfg: dict) -> dict:
    """Run `code` in a subprocess with two CPU devices (``XLA_FLAGS=
    --xla_force_host_platform_device_count=2``), passing `cfg` as JSON in argv[1]; returns the
    JSON object of its last stdout line."""
    env = dict(os.environ, XLA_FLAGS=_xla_flags_with("--xla_force_host_platform_device_count=2"),
               JAX_PLATFORMS="cpu")
    root = pathlib.Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-c", code, json.dumps(cfg)], env=env, cwd=root,
                         capture_output=True, text=True, timeout=600, check=False)
    assert run.returncode == 0, run.stderr[-4000:]
    return json.loads(run.stdout.strip().splitlines()[-1])
