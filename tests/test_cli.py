"""The command line through the real entry point (subprocess): list, run of a tiny case writing
every output, sweep, and bad input refused with exit code 2 and nothing written."""

import json
import os
import subprocess
import sys

import pytest

ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def jisph(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "jisph", *args], capture_output=True,
                          text=True, env=ENV, cwd=cwd, timeout=600)


def test_list_names_every_case():
    r = jisph("list")
    assert r.returncode == 0
    for name in ("ozmen_cagatay_2014", "soares_frazao_2002", "koshizuka_1995",
                 "martin_moyce_1952", "still_tank", "spheric_test5"):
        assert name in r.stdout


def test_version():
    r = jisph("--version")
    assert r.returncode == 0 and r.stdout.strip()


def test_run_writes_every_output(tmp_path):
    out = tmp_path / "mm"
    r = jisph("run", "martin_moyce_1952", "--t-end", "0.1", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    names = {p.name for p in out.iterdir()}
    assert {"gauges.csv", "profiles.csv", "run.json", "front.png", "profiles.png",
            "comparison_martin_moyce_1952_surge_front.csv", "snapshot_t0.100.png"} <= names
    summary = json.loads((out / "run.json").read_text())
    assert summary["stopped"] is None and summary["steps"] > 0
    assert summary["comparisons"][0]["n"] > 0
    for png in out.glob("*.png"):
        assert png.stat().st_size > 5000  # a real image, drawn without a display
    # an existing non-empty directory is not overwritten without --force
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    r = jisph("run", "martin_moyce_1952", "--t-end", "0.1", "--out", str(out), "--quiet")
    assert r.returncode == 2 and "--force" in r.stderr
    assert before == {p.name: p.stat().st_mtime_ns for p in out.iterdir()}


@pytest.mark.parametrize("args, message", [
    (["run", "nosuchcase"], "unknown case 'nosuchcase'"),
    (["run", "still_tank", "--dr", "-1"], "--dr = -1.0: allowed a positive number"),
    (["run", "still_tank", "--t-end", "0"], "--t-end = 0.0: allowed a positive number"),
    (["run", "still_tank", "--set", "physics.bta=0.9"], "no such key"),
    (["run", "still_tank", "--set", "physics.beta=high"], "expected a number"),
    (["run", "still_tank", "--dtype", "float16"], "dtype = 'float16'; allowed"),
    (["validate", "still_tank"], "lists no data to validate against"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "o"
    r = jisph(*args, "--out", str(out), "--quiet")
    assert r.returncode == 2
    assert message in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1  # one line, no traceback
    assert not out.exists()


def test_sweep_runs_members_in_one_compile(tmp_path):
    out = tmp_path / "sw"
    r = jisph("sweep", "martin_moyce_1952", "--vary", "beta=0.90:0.98:3", "--t-end", "0.03",
              "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = (out / "sweep.csv").read_text()
    assert "1 trace(s)" in text and text.count("\n0.9") >= 1
