"""Writing a `Result` into a run directory: gauges.csv, profiles.csv, comparison_*.csv,
plots (gauges, profiles with the data overlaid, snapshots coloured by pressure) and run.json.
Every file is written atomically (temporary file, then rename)."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

from ._output import atomic_write_text, write_csv
from ._scenes import bed_elevation
from ._validate import compare


def _provenance(result) -> list:
    from . import __version__

    c = result.case
    o = c["outputs"]
    lines = [f"jisph {__version__}: case {c.name} ({c.path.name}), dr = {c.dr} m, "
             f"t reached = {result.t[-1]:.4g} s",
             f"{c['case']['reference']}; frame: {c['case']['frame']}",
             "level = water-surface elevation above the channel floor y = 0 (m): the highest "
             "fluid particle within dr of x, + dr/2; the bed elevation where dry"]
    if o["length_scale"] != 1.0 or o["time_scale"] != 1.0:
        lines.append(f"scaled columns: X = x / {o['length_scale']} m, "
                     f"T = t / {o['time_scale']} s, level/L = level / {o['length_scale']} m")
    if result.error is not None:
        lines.append(f"RUN STOPPED EARLY: {result.error}")
    return lines


def write_outputs(result, out: pathlib.Path, plots: bool = True) -> dict:
    """Write every output of `result` into `out`; returns the run.json summary."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    c, o = result.case, result.case["outputs"]
    T = o["time_scale"]
    prov = _provenance(result)
    cols = {"t_s": result.t}
    units = {"t_s": "s"}
    if T != 1.0:
        cols["T"] = result.t / T
    for k, xs in enumerate(result.stations):
        name = f"level_x{xs:+.4f}_m"
        cols[name] = result.station_levels[:, k]
        units[name] = "m"
    cols["front_m"] = result.front
    cols["outflow_m2"] = result.outflow
    cols["lost_particles"] = result.lost
    units.update(front_m="m", outflow_m2="m^2 per unit width", lost_particles="count")
    write_csv(out / "gauges.csv", cols, prov + ["outflow = fluid area that left through the "
                                                 "open end; lost = particles that left the box"],
              units)
    prof = result.profiles
    if prof:
        cols = {"x_m": result.x, "bed_m": bed_elevation(result.scene.info["bed"], result.x)}
        units = {"x_m": "m", "bed_m": "m"}
        for t, lv in prof.items():
            cols[f"level_t{t:.4f}_s"] = lv
            units[f"level_t{t:.4f}_s"] = "m"
        write_csv(out / "profiles.csv", cols, prov, units)
    comparisons = compare(result)
    for cmp in comparisons:
        stem = pathlib.Path(cmp["name"]).stem
        write_csv(out / f"comparison_{stem}.csv",
                  dict(t_s=cmp["t"], x_m=cmp["x"], measured=cmp["measured"],
                       computed=cmp["computed"], rel_error=cmp["error"]),
                  prov + [f"data: cases/data/{cmp['name']} (kind {cmp['kind']})",
                          "rel_error = eq. (22): |computed - measured| / measured",
                          f"mean = {cmp['mean']:.4g}, max = {cmp['max']:.4g} over {cmp['n']} "
                          "points"],
                  {"t_s": "s", "x_m": "m"})
    sim = result.simulation
    hist = sim.history
    summary = dict(
        case=c.name, case_file=str(c.path), settings=c.settings, dr=c.dr,
        t_end=float(result.t[-1]), n_particles=int(result.scene.state.n),
        n_fluid=int(result.scene.geometry.n_fluid), steps=int(sim.steps),
        wall_s=round(result.wall_time, 2),
        cg_mean=float(np.mean(hist["cg_iterations"])) if hist["cg_iterations"] else None,
        cg_max=int(np.max(hist["cg_iterations"])) if hist["cg_iterations"] else None,
        cg_failures=int(sim.cg_failures), reallocations=sim.reallocations,
        lost_particles=int(sim.lost), outflow_m2=float(result.outflow[-1]),
        comparisons=[{k: v for k, v in cmp.items() if k in ("name", "kind", "n", "mean", "max")}
                     for cmp in comparisons],
        stopped=None if result.error is None else str(result.error), versions=_versions())
    atomic_write_text(out / "run.json", json.dumps(summary, indent=2, default=_json))
    if plots:
        plot_result(result, out, comparisons)
    return summary


def _json(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, pathlib.Path):
        return str(v)
    return str(v)


def _versions() -> dict:
    import platform

    import jax

    from . import __version__

    return dict(jisph=__version__, jax=jax.__version__, python=platform.python_version(),
                device=str(jax.devices()[0]))


def _save(fig, path):
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=90, format=path.suffix[1:])
    tmp.replace(path)


def plot_result(result, out: pathlib.Path, comparisons=None) -> list:
    """Gauge series, profiles (data overlaid) and pressure snapshots as PNG (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out)
    c, o = result.case, result.case["outputs"]
    L, T = o["length_scale"], o["time_scale"]
    xl = "x (m)" if L == 1.0 else f"X = x / {L:g} m"
    tl = "t (s)" if T == 1.0 else f"T = t / {T:g} s"
    yl = "level (m)" if L == 1.0 else "level / L"
    bed = result.scene.info["bed"]
    written = []
    comparisons = compare(result) if comparisons is None else comparisons
    if len(result.stations):
        fig, axes = plt.subplots(len(result.stations), 1, sharex=True, squeeze=False,
                                 figsize=(8, 1.6 * len(result.stations) + 0.6))
        for k, (ax, xs) in enumerate(zip(axes[:, 0], result.stations)):
            ax.plot(result.t / T, result.station_levels[:, k] / L, "b-", lw=1, label="jisph")
            ax.set_ylabel(f"{yl}\nx={xs / L:g}")
        axes[-1, 0].set_xlabel(tl)
        axes[0, 0].legend(loc="upper right")
        axes[0, 0].set_title(f"{c.name}: level at the gauges (dr = {c.dr:g} m)")
        fig.tight_layout()
        _save(fig, out / "gauges.png")
        plt.close(fig)
        written.append("gauges.png")
    prof = result.profiles
    if prof:
        fig, axes = plt.subplots(len(prof), 1, sharex=True, squeeze=False,
                                 figsize=(9, 1.5 * len(prof) + 0.6))
        b = bed_elevation(bed, result.x)
        for ax, (t, lv) in zip(axes[:, 0], prof.items()):
            ax.fill_between(result.x / L, b.min() / L, b / L, color="0.6", lw=0)
            ax.plot(result.x / L, lv / L, "b-", lw=1, label="jisph")
            for cmp in comparisons:
                if cmp["kind"] in ("level", "profiles"):
                    m = np.abs(cmp["t"] - t) < 1e-9
                    if m.any():
                        ax.plot(cmp["x"][m] / L, cmp["measured"][m] / L, "k.", ms=3,
                                label=pathlib.Path(cmp["name"]).stem)
            ax.set_ylabel(f"{yl}\nt={t / T:.4g}")
        axes[-1, 0].set_xlabel(xl)
        axes[0, 0].legend(loc="upper right", fontsize=7)
        axes[0, 0].set_title(f"{c.name}: level profiles (dr = {c.dr:g} m)")
        fig.tight_layout()
        _save(fig, out / "profiles.png")
        plt.close(fig)
        written.append("profiles.png")
    for cmp in comparisons:
        if cmp["kind"] == "front" and cmp["n"]:
            fig, ax = plt.subplots(figsize=(6, 4))
            x0 = c["geometry"]["x_start"]
            ax.plot(result.t, result.front - x0, "b-", label="jisph")
            ax.plot(cmp["t"], cmp["x"], "ko", ms=3, label=pathlib.Path(cmp["name"]).stem)
            ax.set_xlabel("t (s)")
            ax.set_ylabel("front from the back wall (m)")
            ax.set_title(f"front: mean eq.(22) error {100 * cmp['mean']:.1f} %")
            ax.legend()
            fig.tight_layout()
            _save(fig, out / "front.png")
            plt.close(fig)
            written.append("front.png")
    g = c["geometry"]
    for t, s in result.snapshots.items():
        fig, ax = plt.subplots(figsize=(min(14, 3 + 10 * (g["x_end"] - g["x_start"])
                                            / max(g["wall_height"], 1e-9) / 4), 3.2))
        x, k, act, p = s["position"], s["kind"], s["active"], s["pressure"]
        sol = k != 0
        ax.scatter(x[sol, 0], x[sol, 1], s=0.5, c="0.3")
        fl = (k == 0) & act
        sc = ax.scatter(x[fl, 0], x[fl, 1], s=1.5, c=p[fl], cmap="viridis")
        fig.colorbar(sc, ax=ax, label="pressure (Pa)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal" if (g["x_end"] - g["x_start"]) < 4 * g["wall_height"] else "auto")
        ax.set_ylim(-3 * c.dr, g["wall_height"] * 1.05)
        ax.set_title(f"{c.name}, t = {t:.3f} s")
        fig.tight_layout()
        name = f"snapshot_t{t:.3f}.png"
        _save(fig, out / name)
        plt.close(fig)
        written.append(name)
    return written


def summary_line(summary: dict) -> str:
    parts = [f"{summary['case']}: {summary['steps']} steps to t = {summary['t_end']:.3g} s in "
             f"{summary['wall_s']:.1f} s", f"CG mean {summary['cg_mean']:.0f}"]
    for cmp in summary["comparisons"]:
        if cmp["n"] and math.isfinite(cmp["mean"]):
            parts.append(f"{cmp['name']}: mean {100 * cmp['mean']:.1f} %, max "
                         f"{100 * cmp['max']:.1f} % ({cmp['n']} points)")
    return "; ".join(parts)
