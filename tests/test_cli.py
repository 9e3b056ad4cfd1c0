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
                 "martin_moyce_1952", "still_tank", "spheric_test5", "stoker_1957",
                 "cadam_bump"):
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
    # the front's definition is in the gauges' header (the one reading, decisions.md D7)
    assert "kernel sum of the fluid reaches 0.5" in (out / "gauges.csv").read_text()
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


def test_a_resolution_beyond_the_memory_is_refused(tmp_path):
    """dr = 1e-9 in the 1 m x 0.5 m tank (5e17 particles) is refused before anything is
    allocated: exit 2, one line with the particle count, the memory and the dr allowed."""
    import re

    out = tmp_path / "o"
    r = jisph("run", "still_tank", "--set", "resolution.dr=1e-9", "--out", str(out), "--quiet")
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert re.search(r"still_tank\.toml: resolution\.dr = 1e-09: about 5e\+17 particles "
                     r"\(5e\+17 fluid, .* wall and dummy\), which would take 2\.96 ZiB of "
                     r"memory at about 7 kB each; this machine has [0-9.]+ [KMGTPE]iB; allowed: "
                     r"resolution\.dr >= [0-9.e-]+ m", r.stderr), r.stderr
    assert not out.exists()


@pytest.mark.slow  # a vmapped sweep through the CLI, about 35 s (ensembles: test_ensemble)
def test_sweep_runs_members_in_one_compile(tmp_path):
    out = tmp_path / "sw"
    r = jisph("sweep", "martin_moyce_1952", "--vary", "beta=0.90:0.98:3", "--t-end", "0.03",
              "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = (out / "sweep.csv").read_text()
    assert "1 trace(s)" in text and text.count("\n0.9") >= 1


# -- frames, restart and plots ---------------------------------------------------------------

RUN_MM = ("run", "martin_moyce_1952", "--t-end", "0.1", "--set", "run.frame_interval=0.02",
          "--set", "outputs.probes=[[0.03, 0.01], [0.8, 0.01]]", "--quiet")  # wet, then dry


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "full"
    r = jisph(*RUN_MM, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_run_writes_frames_for_paraview(uninterrupted):
    """One .vtu per frame (t = 0, every 0.02 s, the end), a .pvd series listing them in
    order, and a verified state file per frame; the .vtu load back with meshio with the
    active particles and the documented fields."""
    import meshio
    import xml.etree.ElementTree as ET

    from jisph._output import load_state

    out = uninterrupted
    vtus = sorted((out / "frames").glob("frame_*.vtu"))
    assert len(vtus) == 6  # t = 0, 0.02, ..., 0.1
    ds = ET.parse(out / "run.pvd").getroot().findall(".//DataSet")
    assert [d.get("file") for d in ds] == [f"frames/{v.name}" for v in vtus]
    times = [float(d.get("timestep")) for d in ds]
    assert times == sorted(times) and abs(times[-1] - 0.1) < 1e-9
    arrays, meta = load_state(out / "state" / "state_00005.npz")
    mesh = meshio.read(vtus[-1])
    assert len(mesh.points) == int(arrays["active"].sum())
    assert {"pressure", "velocity", "density", "kind", "free_surface"} <= set(mesh.point_data)
    assert abs(meta["t"] - 0.1) < 1e-12


def test_gauges_carry_the_pressure_probes(uninterrupted):
    """gauges.csv has a column per probe, its point in the header: the probe in the collapsing
    column reads water pressure, the one far downstream stays dry (0)."""
    import numpy as np

    text = (uninterrupted / "gauges.csv").read_text()
    assert "probe 0 at (x, y) = (0.03, 0.01) m; probe 1 at (x, y) = (0.8, 0.01) m" in text
    rows = [line for line in text.splitlines() if not line.startswith("#")]
    names = rows[0].split(",")
    data = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    p0, p1 = data[:, names.index("p_probe0_Pa")], data[:, names.index("p_probe1_Pa")]
    assert np.all(p0[1:] > 100.0) and np.all(p1 == 0.0)


def test_killed_run_resumes_to_the_same_result(tmp_path, uninterrupted):
    """Kill -9 a run after some frames, leave a truncated newer state file and a temporary
    file behind (a kill in the middle of writing a frame), resume: the final state and the
    gauges equal the uninterrupted run's, bit for bit."""
    import signal
    import time

    import numpy as np

    from jisph._output import load_state

    out = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "jisph", *RUN_MM, "--out", str(out)],
                         env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = out / "state" / "state_00002.npz"
    t0 = time.time()
    while not target.exists() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    states = sorted((out / "state").glob("state_*.npz"))
    assert 3 <= len(states) < 6, "the run was not interrupted in the middle"
    last = states[-1]
    nxt = last.with_name(f"state_{len(states):05d}.npz")
    nxt.write_bytes(last.read_bytes()[:2000])  # a half-written frame
    (out / "state" / f".{nxt.name}.tmp123").write_bytes(b"partial")
    r = jisph("run", "--resume", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "skipping" in r.stderr and nxt.name in r.stderr  # said loudly
    a, _ = load_state(uninterrupted / "state" / "state_00005.npz")
    b, _ = load_state(out / "state" / "state_00005.npz")
    for key in ("position", "velocity", "pressure", "step", "time"):
        assert np.array_equal(a[key], b[key]), key
    assert (uninterrupted / "gauges.csv").read_text() == (out / "gauges.csv").read_text()


@pytest.mark.parametrize("args, message", [
    (["run", "--resume", "{tmp}/nothing"], "is not a jisph run directory"),
    (["run", "still_tank", "--resume", "{tmp}"], "takes no CASE"),
    (["plot", "{tmp}/nothing"], "nothing does not exist"),
])
def test_bad_resume_and_plot_exit_2(tmp_path, args, message):
    r = jisph(*[a.format(tmp=tmp_path) for a in args], "--quiet" if args[0] == "run" else
              "--no-animation")
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "nothing").exists()


def test_load_result_gives_the_state_of_the_last_frame(uninterrupted):
    """A result read back from its run directory has the final particle state (that of the
    newest frame, t = 0.1 s), not an AttributeError of the missing simulation."""
    import numpy as np

    from jisph._output import load_state
    from jisph._run import load_result

    res = load_result(uninterrupted)
    assert res.simulation is None
    arrays, _ = load_state(uninterrupted / "state" / "state_00005.npz")
    st = res.state
    assert float(st.time) == pytest.approx(0.1, abs=1e-12)
    for key in ("position", "velocity", "pressure", "kind", "active", "step"):
        assert np.array_equal(np.asarray(getattr(st, key)), arrays[key]), key


def test_plot_redraws_from_the_run_directory(tmp_path, uninterrupted):
    """`jisph plot OUTDIR` draws the comparison, the snapshots and an animation from the
    files alone (Agg, no display): non-empty images."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(uninterrupted, out)
    for png in out.glob("*.png"):
        png.unlink()
    r = jisph("plot", str(out))
    assert r.returncode == 0, r.stderr
    assert (out / "front.png").stat().st_size > 5000
    assert (out / "snapshot_t0.100.png").stat().st_size > 5000
    anim = [p for p in out.iterdir() if p.name.startswith("animation.")]
    assert len(anim) == 1 and anim[0].stat().st_size > 10000


CALIBRATE = ("--dr", "0.025", "--t-end", "0.16", "--steps", "2", "--quiet")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "cal"
    r = jisph("calibrate", "spheric_test5", *CALIBRATE, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_calibrate_writes_its_fit(calibrated):
    """`jisph calibrate` on a coarse SPHERIC Test 5 to the first measured snapshot: the
    summary and the points are written, the misfit does not grow (Levenberg-Marquardt
    accepts only steps that lower the loss); the summary reports the best iterate, and its
    misfits are the RMS of the written levels against the measured ones."""
    import math

    import numpy as np

    from jisph._output import read_table

    out = calibrated
    s = json.loads((out / "calibration.json").read_text())
    assert s["parameters"] == ["beta", "mu"] and s["points"] > 20
    assert s["misfit_after_m"] <= s["misfit_before_m"]
    best = int(np.argmin(s["loss_history_m2"]))
    for name in ("beta", "mu"):
        assert s["value_history"][name][0] == pytest.approx(s["start"][name], rel=1e-12)
        assert s["calibrated"][name] == s["value_history"][name][best], name
    assert s["misfit_after_m"] == math.sqrt(s["loss_history_m2"][best])
    cols, _, _ = read_table(out / "calibration.csv")
    assert len(cols["t_s"]) == s["points"]
    for which in ("before", "after"):
        rms = math.sqrt(np.mean((cols[f"{which}_m"] - cols["measured_m"]) ** 2))
        assert rms == pytest.approx(s[f"misfit_{which}_m"], rel=1e-9), which


@pytest.mark.slow  # a joint calibration through the CLI, about 1 min (objective: test_experiments)
def test_calibrate_several_cases_jointly(calibrated, tmp_path):
    """Two cases calibrated at once go through the batched rollout; with the same case twice
    the pooled loss is the single loss, so the fit must be the single-case fit."""
    out = tmp_path / "joint"
    r = jisph("calibrate", "spheric_test5", "spheric_test5", *CALIBRATE, "--out", str(out))
    assert r.returncode == 0, r.stderr
    joint = json.loads((out / "calibration.json").read_text())
    single = json.loads((calibrated / "calibration.json").read_text())
    assert joint["case"] == "spheric_test5+spheric_test5"
    assert [e["points"] for e in joint["experiments"]] == [single["points"]] * 2
    assert joint["points"] == 2 * single["points"]
    for name in ("beta", "mu"):
        assert joint["calibrated"][name] == pytest.approx(single["calibrated"][name], rel=1e-6)
    assert joint["misfit_after_m"] == pytest.approx(single["misfit_after_m"], rel=1e-6)
    text = (out / "calibration.csv").read_text()
    assert "experiment: 0 = spheric_test5, 1 = spheric_test5" in text


@pytest.mark.parametrize("args, message", [
    (["martin_moyce_1952"], "has no measured levels or pressures to calibrate against"),
    (["spheric_test5", "--fit", "beta,nu"], "unknown parameter 'nu'"),
    (["spheric_test5", "--optimizer", "sgd"], "--optimizer 'sgd'; allowed"),
    (["spheric_test5", "--secant-scheme", "central"], "--secant-scheme central needs --secant"),
])
def test_calibrate_bad_input_exits_2(tmp_path, args, message):
    out = tmp_path / "o"
    r = jisph("calibrate", *args, "--out", str(out), "--quiet")
    assert r.returncode == 2 and message in r.stderr, r.stderr
    # one error line (warnings about the case's geometry may precede it), no traceback
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("jisph: error:") and message in lines[-1]
    assert "Traceback" not in r.stderr
    assert not out.exists()


FLUID = "[geometry]\nfluid = [{x0 = 0.0, x1 = 0.5, level = 0.2}]\n"


@pytest.mark.parametrize("text, message", [
    ("[geometry]\nx_strat = 1.0\n", "unknown key geometry.x_strat"),
    ("[geometry]\nwall_height = 'tall'\n", "wall_height = 'tall': expected a number"),
    ("[geometry]\nfluid = [{x0 = 0.0, x1 = 2.0, level = 0.2}]\n", "inside the channel"),
    (FLUID + "bed = [{shape = 'rectangle', x0 = 0.2, x1 = 0.3, height = 0.1}]\n", "obstacle"),
    (FLUID + "bed = [{shape = 'polyline', points = [[0.2, 0.0], [0.1, 0.1], [0.3, 0.0]]}]\n",
     "function of x"),
    (FLUID + "[outputs]\ndata = [{file = 'martin_moyce_1952_surge_front.csv', kind = 'level'}]\n",
     "missing column(s) ['t_s', 'x_m', 'h_m']"),
    (FLUID + "[outputs]\ndata = [{file = 'nosuch.csv', kind = 'level'}]\n", "no such file"),
    (FLUID + "[run]\nt_end = -1.0\n", "run.t_end = -1.0; allowed: an end time > 0"),
    (FLUID + "[resolution]\ndr = 0.0\n", "resolution.dr = 0.0; allowed: a spacing > 0"),
])
def test_bad_case_files_exit_2_and_write_nothing(tmp_path, text, message):
    """Every bad case file: exit 2, one line naming the key (or file), the value and what is
    allowed, before anything is written."""
    case = tmp_path / "bad.toml"
    case.write_text(text)
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("earlier results")
    r = jisph("run", str(case), "--out", str(out), "--quiet", "--force")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("jisph: error:") and message in lines[-1], r.stderr
    assert "Traceback" not in r.stderr
    assert [p.name for p in out.iterdir()] == ["keep.txt"]  # untouched, even with --force
