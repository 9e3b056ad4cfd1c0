"""The notebooks run top to bottom at their small size (code cells executed in order, no Jupyter
needed)."""

import json
import math
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _execute(name, tmp_path, monkeypatch) -> dict:
    """Run the code cells of notebooks/NAME at its small size (IPython magics dropped) in
    `tmp_path`; returns the namespace. The figures stay open for the caller."""
    import matplotlib

    matplotlib.use("Agg")
    nb = json.loads((ROOT / "notebooks" / name).read_text())
    cells = ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]
    assert cells
    monkeypatch.setenv("JISPH_NOTEBOOK_SMALL", "1")
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "__notebook__"}
    for k, src in enumerate(cells):
        code = "\n".join(line for line in src.splitlines() if not line.lstrip().startswith("%"))
        exec(compile(code, f"{name} cell {k}", "exec"), ns)  # noqa: S102
    return ns


def test_quickstart_executes(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    ns = _execute("quickstart.ipynb", tmp_path, monkeypatch)
    figs = [plt.figure(n) for n in plt.get_fignums()]
    assert len(figs) >= 4  # scene, flow, levels, comparison
    plt.close("all")
    res = ns["result"]
    assert res.error is None and abs(res.t[-1] - 0.8) < 1e-9
    cmp = ns["cmp"]
    assert cmp["n"] > 20 and cmp["mean"] < 0.25  # Ritter at dr = h0/5: measured 17.6 % (81 points)


def test_calibration_notebook_executes(tmp_path, monkeypatch):
    """notebooks/calibrate_beta.ipynb at its small size: the twin experiment moves β toward
    the truth; the calibration against SPHERIC Test 5's measured profiles reports the fitted
    and held-out points apart and the identifiability of β and μ."""
    import matplotlib.pyplot as plt
    import numpy as np

    ns = _execute("calibrate_beta.ipynb", tmp_path, monkeypatch)
    plt.close("all")
    res = ns["result"]
    assert res.misfit_after < res.misfit_before
    assert abs(res.values["beta"] - ns["BETA_TRUE"]) < abs(ns["BETA_START"] - ns["BETA_TRUE"])
    # the measured part: both sets of points non-empty, apart, and the fitted ones are the
    # loss's (its misfit is their RMS)
    held, split = ns["held"], ns["split"]
    assert 0 < held.sum() < held.size
    assert split["fitted"][0]["points"] == (~held).sum()
    assert split["held out"][0]["points"] == held.sum()
    assert split["fitted"][0]["rms_m"] == pytest.approx(ns["res_s"].misfit_before, rel=1e-9)
    rel = ns["ident"]["calibrated"]["relative"]
    assert len(rel["eigenvalues"]) == 2 and all(math.isfinite(e) for e in rel["direction_errors"])
    assert np.all(np.isfinite([s["rms_m"] for s in split["held out"]]))
