"""Writing a `Result` into a run directory: gauges.csv, profiles.csv, comparison_*.csv,
plots (gauges, profiles with the data overlaid, snapshots coloured by pressure) and run.json.
Every file is written atomically (temporary file, then rename)."""

from __future__ import annotations

import json
import math
import pathlib
import platform

import jax
import numpy as np

from ._output import atomic_write_text, write_csv
from ._scenes import bed_elevation
from ._validate import AHEAD_DEPTHS, BORE_COLUMNS, compare
from ._version import __version__
from ._output import RunDirectory, load_state
from ._run import read_case_file


def _provenance(result) -> list:
    c = result.case
    o = c["outputs"]
    lines = [f"jisph {__version__}: case {c.name} ({c.path.name}), dr = {c.dr} m, "
             f"t reached = {result.t[-1]:.4g} s",
             f"{c['case']['reference']}; frame: {c['case']['frame']}",
             "level = water-surface elevation above the channel floor y = 0 (m): the highest "
             "point above x where the kernel sum of the fluid reaches 0.5 (docs/decisions.md "
             "D7); the bed elevation where dry"]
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
    probe_lines = []
    for k, (px, py) in enumerate(result.probes):
        name = f"p_probe{k}_Pa"
        cols[name] = result.probe_pressures[:, k]
        units[name] = "Pa"
        probe_lines.append(f"probe {k} at (x, y) = ({px:g}, {py:g}) m")
    if probe_lines:
        probe_lines = ["; ".join(probe_lines) + ": the kernel-weighted mean pressure of the "
                       "active fluid particles within 2h (0 where none: a dry sensor)"]
    cols["front_m"] = result.front
    cols["outflow_m2"] = result.outflow
    cols["lost_particles"] = result.lost
    units.update(front_m="m", outflow_m2="m^2 per unit width", lost_particles="count")
    front = ("front = the largest x where the kernel sum of the fluid reaches 0.5 "
             "(docs/decisions.md D7)")
    write_csv(out / "gauges.csv", cols, prov + [front + "; outflow = fluid area that left "
                                                 "through the open end; lost = particles that "
                                                 "left the box"] + probe_lines, units)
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
        if "bore" in cmp:
            _write_bore(out / f"bore_{stem}.csv", cmp["bore"], prov)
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
        guarded_positions=int(np.sum(hist["guarded"])),
        rejected_steps=int(getattr(sim, "rejected", 0)),
        scheme=result.scene.config.scheme.describe(),
        neighbour_rebuilds=int(np.sum(np.asarray(hist["rebuilt"]) == 1)),
        comparisons=[_comparison_summary(cmp) for cmp in comparisons],
        stopped=None if result.error is None else str(result.error), versions=_versions())
    atomic_write_text(out / "run.json", json.dumps(summary, indent=2, default=_json))
    if plots:
        plot_result(result, out, comparisons)
    return summary


def _comparison_summary(cmp: dict) -> dict:
    out = {k: v for k, v in cmp.items() if k in ("name", "kind", "n", "mean", "max")}
    if "bore" in cmp:
        b = cmp["bore"]
        out["bore"] = {k: b[k] for k in ("still_level", "n_ahead", "floor_ahead", "floor_all",
                                         "floor_abs_all", "floor_rel_all",
                                         "error_ahead", "error_behind")}
        out["bore"]["snapshots"] = b["rows"]
    return out


def _write_bore(path, bore: dict, prov: list) -> None:
    rows = bore["rows"]
    # no snapshot (a run stopped before the first measured time): the columns, no rows
    cols = {k: np.array([r[k] for r in rows]) for k in BORE_COLUMNS}
    write_csv(path, cols, prov + [
        f"bore front = the furthest x where the level exceeds {bore['threshold']:.4g} m "
        f"(the still level {bore['still_level']:.4g} m + half of it); lead = computed - measured",
        f"ahead = measured points more than {AHEAD_DEPTHS:g} still depths past the measured "
        "front, where the water is at rest; floor_ahead = eq. (22) error of the still level "
        "itself there (the data's own error); error_ahead / error_behind = the computed "
        "level's eq. (22) error; abs_ahead = mean |measured - still level| ahead (m); "
        "floor_abs / floor_rel = what a model exact to the true surface scores on the "
        "snapshot's points if the rest of it is digitised as well as its still water, in "
        "metres / in relative terms",
        f"over all snapshots: {bore['n_ahead']} points ahead, floor {bore['floor_ahead']:.4g} "
        f"(contributes {bore['floor_all']:.4g} to the mean over every point), computed "
        f"{bore['error_ahead']:.4g} ahead and {bore['error_behind']:.4g} behind; "
        f"digitisation floors over every point {bore['floor_abs_all']:.4g} (abs), "
        f"{bore['floor_rel_all']:.4g} (rel)"],
        {"t": "s", "front_measured": "m", "front_computed": "m", "lead": "m",
         "abs_ahead": "m"})


def _json(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, pathlib.Path):
        return str(v)
    return str(v)


def _versions() -> dict:

    return dict(jisph=__version__, jax=jax.__version__, python=platform.python_version(),
                device=str(jax.devices()[0]))


def _save(fig, path):
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=90, format=path.suffix[1:])
    tmp.replace(path)


def _finish(fig, out: pathlib.Path, name: str, written: list):
    """Lay out, save (atomically) and close a figure; note its name."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    _save(fig, out / name)
    plt.close(fig)
    written.append(name)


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
            for cmp in comparisons:  # measured series at this gauge, as levels
                m = (np.abs(cmp["x"] - xs) < 1e-9) if cmp["kind"] in ("level", "depth") \
                    else np.zeros(0, bool)
                if m.any():
                    base = bed_elevation(bed, cmp["x"][m]) if cmp["kind"] == "depth" else 0.0
                    ax.plot(cmp["t"][m] / T, (cmp["measured"][m] + base) / L, "k.", ms=3,
                            label=pathlib.Path(cmp["name"]).stem)
            ax.set_ylabel(f"{yl}\nx={xs / L:g}")
        axes[-1, 0].set_xlabel(tl)
        axes[0, 0].legend(loc="upper right")
        axes[0, 0].set_title(f"{c.name}: level at the gauges (dr = {c.dr:g} m)")
        _finish(fig, out, "gauges.png", written)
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
        _finish(fig, out, "profiles.png", written)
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
            _finish(fig, out, "front.png", written)
    for cmp in comparisons:
        if cmp["kind"] == "pressure" and cmp["n"]:
            ph, big_h, k = c["physics"], cmp["H"], cmp["probe"]
            ts = math.sqrt(big_h / ph["g"])
            fig, ax = plt.subplots(figsize=(8, 3.5))
            ax.plot(result.t / ts, result.probe_pressures[:, k] / (ph["rho0"] * ph["g"] * big_h),
                    "b-", lw=0.8, label="jisph")
            ax.plot(cmp["t"] / ts, cmp["measured"], "ko", ms=3, label=pathlib.Path(
                cmp["name"]).stem + f" (P >= {cmp['p_min']:g} compared)")
            px, py = result.probes[k]
            ax.set_xlabel("T = t sqrt(g/H)")
            ax.set_ylabel("P = p / (rho0 g H)")
            ax.set_title(f"{c.name}: pressure at ({px:g}, {py:g}) m (dr = {c.dr:g} m), mean "
                         f"eq.(22) error {100 * cmp['mean']:.1f} %", fontsize=9)
            ax.legend(fontsize=7)
            fig.tight_layout()
            name = f"pressure_probe{k}.png"
            _save(fig, out / name)
            plt.close(fig)
            written.append(name)
    g = c["geometry"]
    for t, s in result.snapshots.items():
        fig, ax = plt.subplots(figsize=(min(14, 3 + 10 * (g["x_end"] - g["x_start"])
                                            / max(g["wall_height"], 1e-9) / 4), 3.2))
        x, k, act, p = s["position"], s["kind"], s["active"], s["pressure"]
        sol = k != 0
        ax.scatter(x[sol, 0], x[sol, 1], s=0.5, c="0.3")
        fl = (k == 0) & act
        lo, hi = _pressure_range(p[fl])
        sc = ax.scatter(x[fl, 0], x[fl, 1], s=1.5, c=p[fl], cmap="viridis", vmin=lo, vmax=hi)
        fig.colorbar(sc, ax=ax, label="pressure (Pa), 1-99 % range", extend="both")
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


def _pressure_range(p):
    """Colour limits: the 1st and 99th percentiles (a few particles in tension at a front
    would otherwise wash out the hydrostatic field)."""
    if p.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(p, [1, 99])
    return float(min(lo, 0.0)), float(max(hi, lo + 1e-9))


def summary_line(summary: dict) -> str:
    parts = [f"{summary['case']}: {summary['steps']} steps to t = {summary['t_end']:.3g} s in "
             f"{summary['wall_s']:.1f} s", f"CG mean {summary['cg_mean']:.0f}"]
    for cmp in summary["comparisons"]:
        if cmp["n"] and math.isfinite(cmp["mean"]):
            parts.append(f"{cmp['name']}: mean {100 * cmp['mean']:.1f} %, max "
                         f"{100 * cmp['max']:.1f} % ({cmp['n']} points)")
    return "; ".join(parts)


def animate(run_dir, path=None, fps: int = 8) -> pathlib.Path:
    """An animation of the frames of a run directory, particles coloured by pressure with the
    walls and the bed drawn: ``animation.mp4`` where ffmpeg is available, else
    ``animation.gif`` (Pillow, which matplotlib depends on). Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    rd = RunDirectory.open(run_dir)
    case = read_case_file(rd.path)
    states = sorted(rd.state_dir.glob("state_*.npz"))
    frames = []
    for f in states:
        try:
            a, meta = load_state(f, ("position", "pressure", "kind", "active"))
        except ValueError:
            continue  # an incomplete frame is skipped (latest_complete_frame warns about it)
        frames.append((meta["t"], a))
    if len(frames) < 2:
        raise ValueError(f"{rd.state_dir}: {len(frames)} complete frame(s); an animation needs "
                         "at least 2 (set run.frame_interval)")
    use_ffmpeg = animation.writers.is_available("ffmpeg")
    path = pathlib.Path(path) if path else rd.path / ("animation.mp4" if use_ffmpeg
                                                      else "animation.gif")
    g = case["geometry"]
    span = g["x_end"] - g["x_start"]
    fig, ax = plt.subplots(figsize=(min(14, 3 + 2.5 * span / max(g["wall_height"], 1e-9)),
                                    3.4))
    a0 = frames[0][1]
    k = a0["kind"]
    sol = k != 0
    ax.scatter(a0["position"][sol, 0], a0["position"][sol, 1], s=0.5, c="0.3")
    lo, hi = _pressure_range(np.concatenate([a["pressure"][(a["kind"] == 0) & a["active"]]
                                             for _, a in frames]))
    fl0 = (k == 0) & a0["active"]
    sc = ax.scatter(a0["position"][fl0, 0], a0["position"][fl0, 1], s=1.5,
                    c=a0["pressure"][fl0], cmap="viridis", vmin=lo, vmax=hi)
    fig.colorbar(sc, ax=ax, label="pressure (Pa), 1-99 % range", extend="both")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_xlim(g["x_start"] - 3 * case.dr, g["x_end"] + 3 * case.dr)
    ax.set_ylim(-3 * case.dr, g["wall_height"] * 1.05)
    if span < 4 * g["wall_height"]:
        ax.set_aspect("equal")
    title = ax.set_title("")
    fig.tight_layout()

    def draw(i):
        t, a = frames[i]
        fl = (a["kind"] == 0) & a["active"]
        sc.set_offsets(a["position"][fl])
        sc.set_array(a["pressure"][fl])
        title.set_text(f"{case.name}, t = {t:.3f} s")
        return sc, title

    anim = animation.FuncAnimation(fig, draw, frames=len(frames), blit=False)
    writer = animation.FFMpegWriter(fps=fps) if use_ffmpeg else animation.PillowWriter(fps=fps)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    anim.save(tmp, writer=writer, dpi=80)
    tmp.replace(path)
    plt.close(fig)
    return path
