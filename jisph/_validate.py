"""Validation runs against measured data, shared by the tests and the validation report.

Relative error of eq. (22): |X_computed − X_measured| / X_measured, per point, with mean and
maximum over the measured range.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ._data import read_csv
from ._scenes import case_params, column_collapse, front_position
from ._simulate import Simulation
from ._cases import load_case

A_MARTIN_MOYCE = 2.25 * 0.0254  # the larger column of Martin & Moyce (1952), a = 2.25 in


def relative_error(computed, measured):
    """Eq. (22) per point (as a fraction, not %)."""
    computed, measured = np.asarray(computed, float), np.asarray(measured, float)
    return np.abs(computed - measured) / np.abs(measured)


def martin_moyce(a_over_dr=20, T_end=None, tank_over_a=15.0, a=A_MARTIN_MOYCE, chunk_steps=128,
                 **config):
    """Collapse of a column H = 2a on a dry flat bed against Martin & Moyce (1952).

    The scheme and the physics are those of ``cases/martin_moyce_1952.toml`` (its [scheme]
    and [physics]) and the front is the one reading of every case (`_reading.front`), so the
    tests and the case run measure one configuration; ``params`` and keyword arguments of
    `scene_config` (scheme stages included) override them.
    Returns a dict with the computed front Z(T), the errors per series, and the run time.
    """

    case = load_case("martin_moyce_1952")
    solver = dict(case["solver"])
    stages = dict(case["scheme"])
    config = {**solver, "scheme": stages.pop("name"), **stages, **config}
    if config.get("params") is None:
        config["params"] = case_params(case, 2 * a, config["dtype"])
    data = read_csv("martin_moyce_1952_surge_front.csv", required=("series", "T", "Z"))
    t_scale = math.sqrt(2 * case["physics"]["g"] / a)
    if T_end is None:
        T_end = float(np.max(data["T"]))
    dr = a / a_over_dr
    scene = column_collapse(a=a, dr=dr, tank_length=tank_over_a * a, **config)
    sim = Simulation.from_scene(scene, chunk_steps=chunk_steps)
    T_out = np.arange(0.1, T_end + 1e-9, 0.1)
    Z = []
    t0 = time.perf_counter()
    h = float(scene.params.h_over_dr) * dr
    for T in T_out:
        s = sim.advance(float(T) / t_scale)
        Z.append(front_position(s, dr, h) / a)
    wall = time.perf_counter() - t0
    T_c, Z_c = np.concatenate([[0.0], T_out]), np.concatenate([[1.0], Z])
    out = dict(a=a, dr=dr, a_over_dr=a_over_dr, scheme=scene.config.scheme.describe(),
               n_particles=scene.state.n,
               n_fluid=scene.geometry.n_fluid, steps=sim.steps, wall_s=wall,
               cg_mean=float(np.mean(sim.history["cg_iterations"])), T=T_c, Z=Z_c,
               series={})
    for name in np.unique(data["series"]):
        m = (data["series"] == name) & (data["T"] <= T_end + 1e-9)
        # the front cannot pass the tank's end wall: compare only while it is on the bed
        zc = np.interp(data["T"][m], T_c, Z_c)
        keep = data["Z"][m] < tank_over_a - 1.0
        err = relative_error(zc[keep], data["Z"][m][keep])
        out["series"][str(name)] = dict(T=data["T"][m][keep], Z=data["Z"][m][keep],
                                        Z_computed=zc[keep], error=err,
                                        mean=float(err.mean()), max=float(err.max()))
    all_err = np.concatenate([v["error"] for v in out["series"].values()])
    out["mean"], out["max"] = float(all_err.mean()), float(all_err.max())
    return out


def overturned(x):
    """Mask of the points of a digitised profile polyline that lie in an x-range the polyline
    covers more than once (an overturning front or jet)."""
    x = np.asarray(x, float)
    lo, hi = np.minimum(x[:-1], x[1:]), np.maximum(x[:-1], x[1:])
    cover = np.array([np.sum((lo <= xi) & (xi <= hi)) for xi in x])
    # an interior point of a single-valued polyline lies on two segments (its own joints)
    ends = np.zeros(len(x), bool)
    ends[[0, -1]] = True
    return cover > np.where(ends, 1, 2)


def data_points(case, entry: dict, t_end: float, drop_overturned: bool = False):
    """``(t, x, measured level)`` (s, m, m) of a "level" or "profiles" data entry of `case`
    (of a "depth" entry: the measured depth above the bed), selected as every comparison and
    calibration uses them: t ≤ t_end (and the entry's t_max), x inside the channel (and ≤
    x_max); "level" and "depth" only depths h > 2 dr, which the particles resolve (eq. 22
    divides by h; a "level" table is on a flat bed, where level = depth); optionally without
    the overturned parts of each digitised profile (`overturned`)."""
    g = case["geometry"]
    x_hi = min(g["x_end"], entry.get("x_max", np.inf))
    t_hi = min(entry.get("t_max", np.inf), t_end) + 1e-12
    if entry["kind"] in ("level", "depth"):
        d = read_csv(entry["file"], required=("t_s", "x_m", "h_m"))
        t, x, y = d["t_s"], d["x_m"], d["h_m"]
        keep = y > 2 * case.dr
    elif entry["kind"] == "profiles":
        d = read_csv(entry["file"], required=("t_s", "x_cm", "y_cm"))
        t, x, y = d["t_s"], d["x_cm"] / 100.0, d["y_cm"] / 100.0
        keep = np.ones(len(t), bool)
        if drop_overturned:
            for tt in np.unique(t):
                m = np.flatnonzero(t == tt)
                keep[m] &= ~overturned(x[m])
    else:
        raise ValueError(f"data kind {entry['kind']!r} has no level points")
    keep &= (t <= t_hi) & (x >= g["x_start"]) & (x <= x_hi)
    return t[keep], x[keep], y[keep]


def pressure_points(case, entry: dict, t_end: float):
    """``(t, measured P)`` (s, dimensionless P = p / (ρ0 g H)) of a "pressure" data entry of
    `case` (columns T = t sqrt(g/H), P), selected as every comparison and calibration uses
    them: t ≤ t_end and P ≥ the entry's p_min (eq. 22 divides by P), in time order."""
    d = read_csv(entry["file"], required=("T", "P"))
    t = d["T"] * math.sqrt(entry["H"] / case["physics"]["g"])
    keep = (t <= t_end + 1e-12) & (d["P"] >= entry["p_min"])
    o = np.argsort(t[keep], kind="stable")
    return t[keep][o], d["P"][keep][o]


BORE_RISE = 0.5  # a bore front is where the level first exceeds the still level by half of it
BORE_COLUMNS = ("t", "front_measured", "front_computed", "lead", "n_ahead", "n_behind",
                "floor_ahead", "error_ahead", "error_behind", "abs_ahead", "floor_abs",
                "floor_rel")  # of each `bore_analysis` row
AHEAD_DEPTHS = 2.0  # measured points this many still depths past the measured front are "ahead"


def _front(x, level, threshold):
    """The furthest x at which `level` exceeds `threshold` (nan where it never does)."""
    over = np.asarray(level) > threshold
    return float(np.max(np.asarray(x)[over])) if over.any() else math.nan


def bore_analysis(result, cmp: dict, still_level: float) -> dict:
    """Where the error of a "profiles" comparison comes from, for a wave running into water at
    rest at `still_level` (m).

    Per snapshot: the measured and computed bore fronts (the furthest x where the level exceeds
    ``(1 + BORE_RISE)·still_level``; the computed one from `Result.level` every dr/4), and the
    measured points "ahead" (more than ``AHEAD_DEPTHS`` still depths past the measured front),
    where the water must still be at rest. There the exact still level, compared with the data
    by eq. (22), gives the data's own error (the digitisation's floor: no model can do better
    on those points), beside the computed error ahead of and behind the front.

    The still water ahead also shows how well a snapshot was digitised: ``abs_ahead`` is the
    mean |measured − still level| there (m). If the rest of the snapshot is digitised as well,
    a model exact to the true surface scores on its points behind the front abs_ahead /
    measured (``floor_abs``: the same error in metres) or the snapshot's floor_ahead
    (``floor_rel``: the same relative error), and on the points ahead their own error. A
    snapshot without points ahead counts 0 (a lower bound). The ``*_all`` figures are means
    over every point.
    """
    threshold = (1.0 + BORE_RISE) * still_level
    g = result.case["geometry"]
    xs = np.arange(g["x_start"], g["x_end"] + 1e-12, result.case.dr / 4)
    t, x, meas, err = cmp["t"], cmp["x"], cmp["measured"], cmp["error"]
    ahead = np.zeros(len(t), bool)
    rows = []
    best = {"abs": np.zeros(len(t)), "rel": np.zeros(len(t))}  # per point, see above
    for tt in np.unique(t):
        m = t == tt
        xf_m = _front(x[m], meas[m], threshold)
        xf_c = _front(xs, result.level(xs, np.full_like(xs, tt)), threshold)
        a = m & (x > xf_m + AHEAD_DEPTHS * still_level)
        ahead |= a
        b = m & ~a
        own = relative_error(still_level, meas[a])  # the data's own error ahead
        mad = _mean(np.abs(meas[a] - still_level))
        if a.any():
            best["abs"][a] = best["rel"][a] = own
            best["abs"][b] = mad / np.abs(meas[b])
            best["rel"][b] = own.mean()
        rows.append(dict(zip(BORE_COLUMNS, (
            float(tt), xf_m, xf_c, xf_c - xf_m, int(a.sum()), int(b.sum()),
            _mean(own), _mean(err[a]), _mean(err[b]),
            mad, _mean(best["abs"][m]), _mean(best["rel"][m])))))
    floor = relative_error(still_level, meas[ahead])
    return dict(still_level=still_level, threshold=threshold, rows=rows, ahead=ahead,
                n_ahead=int(ahead.sum()), floor_ahead=_mean(floor),
                floor_all=float(floor.sum() / len(err)) if len(err) else math.nan,
                floor_abs_all=_mean(best["abs"]), floor_rel_all=_mean(best["rel"]),
                error_ahead=_mean(err[ahead]), error_behind=_mean(err[~ahead]))


def _mean(v):
    v = np.asarray(v, float)
    return float(v.mean()) if v.size else math.nan


def compare(result) -> list:
    """Eq. (22) against every data set the case lists in ``[outputs] data``.

    kinds: "pressure" (T, P with T = t sqrt(g/H), P = p / (rho0 g H) at the entry's probe;
    only P >= p_min), "level" (columns t_s, x_m, h_m: the level at (x, t); only depths
    h > 2 dr, which the particles resolve, since eq. 22 divides by h; only t <= t_max,
    x <= x_max), "depth"
    (the same columns and rules; h is the depth above the bed, compared with
    `Result.depth`), "front" (T, Z with T = t sqrt(2g/a),
    Z = front/a from the back wall; optional series; only Z <= x_max/a), "profiles"
    (t_s, x_cm, y_cm: the level at the measured points).
    Returns one dict per data set: name, kind, n, mean, max, and the points compared; with
    the entry's ``still_level``, also "bore" (`bore_analysis`).
    """
    out = []
    case = result.case
    x0 = case["geometry"]["x_start"]
    t_run = result.t[-1]
    for entry in case["outputs"]["data"]:
        kind, name = entry["kind"], entry["file"]
        if kind == "front":
            d = read_csv(name, required=("T", "Z"))
            a = entry["a"]
            scale = math.sqrt(2 * case["physics"]["g"] / a)
            t = d["T"] / scale
            keep = (t <= t_run + 1e-12) & (d["T"] > 0)
            if "x_max" in entry:
                keep &= d["Z"] * a <= entry["x_max"] - x0
            t, meas = t[keep], d["Z"][keep]
            x = meas * a
            comp = (np.interp(t, result.t, result.front) - x0) / a
        elif kind == "pressure":
            ph = case["physics"]
            big_h, k = entry["H"], entry["probe"]
            t, meas = pressure_points(case, entry, t_run)
            x = np.full_like(t, result.probes[k, 0])
            comp = np.interp(t, result.t, result.probe_pressures[:, k]) / (
                ph["rho0"] * ph["g"] * big_h)
        else:  # "level", "depth", "profiles"
            t, x, meas = data_points(case, entry, t_run)
            comp = result.depth(x, t) if kind == "depth" else result.level(x, t)
        err = relative_error(comp, meas)
        if kind == "pressure":
            extra = dict(probe=k, H=big_h, p_min=entry["p_min"])
        else:
            extra = {}
        row = dict(name=name, kind=kind, n=int(len(err)), **extra,
                   mean=float(err.mean()) if len(err) else math.nan,
                   max=float(err.max()) if len(err) else math.nan,
                   t=t, x=x, measured=meas, computed=comp, error=err)
        if "still_level" in entry:
            row["bore"] = bore_analysis(result, row, entry["still_level"])
        out.append(row)
    return out
