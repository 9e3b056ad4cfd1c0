"""The quickstart notebook runs top to bottom at its small size (code cells executed in order,
no Jupyter needed; the calibration notebook is executed in test_calibrate.py)."""

import json
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_quickstart_executes(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nb = json.loads((ROOT / "notebooks" / "quickstart.ipynb").read_text())
    cells = ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]
    monkeypatch.setenv("JISPH_NOTEBOOK_SMALL", "1")
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "__notebook__"}
    for k, src in enumerate(cells):
        exec(compile(src, f"quickstart.ipynb cell {k}", "exec"), ns)  # noqa: S102
    figs = [plt.figure(n) for n in plt.get_fignums()]
    assert len(figs) >= 4  # scene, flow, levels, comparison
    plt.close("all")
    res = ns["result"]
    assert res.error is None and abs(res.t[-1] - 0.8) < 1e-9
    cmp = ns["cmp"]
    assert cmp["n"] > 20 and cmp["mean"] < 0.25  # Ritter at dr = h0/5: measured 17.6 % (81 points)
