"""A plain, non-editable install runs its cases (issue 29: cases shipped as package data).

How the fresh venv gets the test environment's dependencies without downloading anything and
without seeing the editable jisph of that environment:

- it is created with ``python -m venv --without-pip --system-site-packages`` from this
  interpreter. `venv` always builds on the *base* interpreter (``sys.base_prefix``), so when the
  tests run in a venv (``.venv``) the new venv's "system" site-packages are the base Python's,
  not ``.venv``'s, and jax is not among them;
- so a ``.pth`` file in the new venv lists this interpreter's site-packages folders. A line
  that is a path only appends that folder to ``sys.path``: the ``.pth`` files *inside* it (the
  editable install's ``__editable__.jisph-*.pth``, which installs the finder that maps `jisph`
  to the source tree) are not executed, and the new venv's own site-packages come first;
- pip is this environment's, run for the new interpreter (``pip --python NEW/bin/python``),
  ``--no-deps --no-build-isolation`` (the setuptools at hand, no index), from a copy of the
  files an sdist holds (pyproject.toml, README.md, jisph/, cases/), so the build writes nothing
  into the working tree;
- the commands run from a directory outside the repository with PYTHONPATH unset, and the test
  checks that the new interpreter imports `jisph` (and finds its cases) inside the new venv.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import site
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _run(cmd, cwd, env, timeout=300):
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{cmd} exited {p.returncode}:\n{p.stdout}\n{p.stderr}"
    return p.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(python, jisph script, env, work dir) of a fresh venv with jisph installed from a copy."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("jisph", "cases"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    venv = tmp / "venv"
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "VIRTUAL_ENV")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_NO_INDEX"] = "1"  # nothing is downloaded
    _run([sys.executable, "-m", "venv", "--without-pip", "--system-site-packages", str(venv)],
         tmp, env)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path("
                              "'purelib'))"], capture_output=True, text=True, check=True,
                             env=env).stdout.strip()
    outer = [p for p in site.getsitepackages() if os.path.isdir(p)]
    pathlib.Path(purelib, "_jisph_test_outer_site.pth").write_text("\n".join(outer) + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
          "--no-build-isolation", str(src)], tmp, env)
    work = tmp / "work"
    work.mkdir()
    return py, venv / "bin" / "jisph", env, work


def test_non_editable_install_imports_its_own_copy(installed):
    py, _, env, work = installed
    out = _run([str(py), "-c", "import jisph, jisph._data as d; print(jisph.__file__); "
                "print(d.CASES_DIR)"], work, env).split()
    venv = py.parent.parent.resolve()
    for line in out:
        assert pathlib.Path(line).resolve().is_relative_to(venv), (line, venv)
    assert (pathlib.Path(out[1]) / "data" / "ritter_dry_h0_0p25.csv").is_file()


def test_non_editable_install_lists_and_runs_a_case(installed):
    _, jisph, env, work = installed
    listing = _run([str(jisph), "list"], work, env)
    names = {line.split()[0] for line in listing.splitlines() if line.strip()}
    assert names == {p.stem for p in (ROOT / "cases").glob("*.toml")} - {"defaults"}
    out = work / "run"
    _run([str(jisph), "run", "ozmen_cagatay_2014", "--t-end", "0.02", "--out", str(out),
          "--quiet"], work, env)
    for name in ("run.json", "case.json", "gauges.csv", "run.pvd",
                 "comparison_ritter_dry_h0_0p25.csv"):
        assert (out / name).is_file(), name
    gauges = [line for line in (out / "gauges.csv").read_text().splitlines()
              if line and not line.startswith("#")]
    assert len(gauges) >= 3  # a header and the samples at t = 0, 0.02 s
