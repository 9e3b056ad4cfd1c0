"""Fitted against lattice walls (`geometry.walls`): still water over slopes, and what the
staircase costs the flood waves.

Runs, each with both wall builders unless said otherwise:
- "still": the pools at rest over the hump and the sill (`tests/data/still_*.toml`, the still
  tank's scheme), dr = 0.01, 1 s: largest and median speed against 1e-3 √(gH).
- "hump": ozmen_cagatay_2014 to 2 s at dr = 0.025 (and lattice walls at 0.0125): the station
  levels every 0.02 s, their mean absolute difference between the runs, the Ritter error.
- "cadam": cadam_bump to 12 s at dr = 0.05: the gauges' eq.-(22) error, overall and per
  gauge, and the bed guard's put-backs.
- "drain": the default tests' drain (a 22° slope, open end) to 1.5 and 4 s: particles left in
  the channel and lost through the walls.

    python -m benchmarks.investigations.wall_representation [--only still hump cadam drain]

Writes `benchmarks/results/wall_representation.json` (about 35 min on 2 cores, all parts).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import platform
import time
import warnings

import numpy as np

RESULTS = pathlib.Path(__file__).resolve().parent.parent / "results"
TESTS_DATA = pathlib.Path(__file__).parent.parent / "tests" / "data"
WALLS = ("fitted", "lattice")


def _run(case):
    import jisph

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = jisph.simulate(case, raise_on_stop=False)
    return r, time.perf_counter() - t0


def _speeds(r):
    from jisph._state import Kind

    fluid = np.asarray(r.state.kind) == Kind.FLUID
    sp = np.linalg.norm(np.asarray(r.state.velocity), axis=1)[fluid]
    return float(sp.max()), float(np.median(sp))


def still():
    import jisph

    out = []
    for name in ("still_hump", "still_sill"):
        for walls in WALLS:
            case = jisph.load_case(TESTS_DATA / f"{name}.toml", **{"geometry.walls": walls})
            r, wall = _run(case)
            vmax, vmed = _speeds(r)
            level = case["geometry"]["fluid"][0]["level"]
            out.append(dict(case=name, walls=walls, dr=case.dr, t_end=case.t_end, v_max=vmax,
                            v_median=vmed, bound=1e-3 * math.sqrt(9.81 * level),
                            error=str(r.error) if r.error else None, wall_s=wall))
            print(out[-1], flush=True)
    return out


def hump():
    import jisph
    from jisph._validate import compare

    xs = np.array([-0.15, 0.15, 0.75, 1.5, 1.75, 2.0])
    ts = np.arange(0.0, 2.0 + 1e-9, 0.02)
    runs, levels = [], {}
    for walls, dr in (("fitted", 0.025), ("lattice", 0.025), ("lattice", 0.0125)):
        case = jisph.load_case("ozmen_cagatay_2014", dr=dr,
                               **{"geometry.walls": walls, "run.t_end": 2.0})
        r, wall = _run(case)
        levels[(walls, dr)] = np.array([r.level(xs, np.full_like(xs, t)) for t in ts])
        (c,) = compare(r)
        runs.append(dict(walls=walls, dr=dr, ritter_mean=c["mean"], ritter_n=c["n"],
                         steps=len(r.simulation.history["dt"]), lost=int(r.lost[-1]),
                         error=str(r.error) if r.error else None, wall_s=wall))
        print(runs[-1], flush=True)

    def diff(a, b):
        return np.nanmean(np.abs(levels[a] - levels[b]), axis=0).tolist()

    return dict(stations_m=xs.tolist(), runs=runs,
                lattice_minus_fitted_at_0025=diff(("lattice", 0.025), ("fitted", 0.025)),
                lattice_0125_minus_lattice_0025=diff(("lattice", 0.0125), ("lattice", 0.025)),
                lattice_0125_minus_fitted_0025=diff(("lattice", 0.0125), ("fitted", 0.025)))


def cadam(t_end=12.0):
    import jisph
    from jisph._data import read_csv
    from jisph._scenes import bed_elevation
    from jisph._validate import compare, relative_error

    data = read_csv("cadam_triangular_bump_gauges.csv", required=("t_s", "x_m", "h_m"))
    out = []
    for walls in WALLS:
        case = jisph.load_case("cadam_bump", **{"geometry.walls": walls, "run.t_end": t_end})
        r, wall = _run(case)
        (c,) = compare(r)
        per = {}
        for k, xg in enumerate(r.stations):
            m = (data["x_m"] == xg) & (data["t_s"] <= t_end) & (data["h_m"] > 2 * case.dr)
            bed = float(bed_elevation(r.scene.info["bed"], np.array([xg]))[0])
            comp = np.interp(data["t_s"][m], r.t, r.station_levels[:, k]) - bed
            per[f"{xg:g}"] = float(np.mean(relative_error(comp, data["h_m"][m])))
        out.append(dict(walls=walls, dr=case.dr, t_end=t_end, mean=c["mean"], max=c["max"],
                        n=c["n"], per_gauge_mean=per,
                        guarded=int(np.sum(r.simulation.history["guarded"])),
                        lost=int(r.lost[-1]), error=str(r.error) if r.error else None,
                        wall_s=wall))
        print(out[-1], flush=True)
    return out


def drain():
    import jisph
    from jisph._state import Kind

    out = []
    for walls in WALLS:
        for t_end in (1.5, 4.0):
            case = jisph.load_case(TESTS_DATA / "drain.toml",
                                   **{"geometry.walls": walls, "run.t_end": t_end})
            r, wall = _run(case)
            kind = np.asarray(r.state.kind)
            left = int(np.asarray(r.state.active)[kind == Kind.FLUID].sum())
            out.append(dict(walls=walls, t_end=t_end, n_fluid=int(r.scene.geometry.n_fluid),
                            remaining=left, lost=int(r.lost[-1]),
                            outflow_particles=float(r.outflow[-1] / case.dr**2),
                            error=str(r.error) if r.error else None, wall_s=wall))
            print(out[-1], flush=True)
    return out


PARTS = dict(still=still, hump=hump, cadam=cadam, drain=drain)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=list(PARTS), default=list(PARTS))
    args = ap.parse_args(argv)
    from .._common import cpu_model

    path = RESULTS / "wall_representation.json"
    res = json.loads(path.read_text()) if path.exists() else {}
    for name in args.only:
        res[name] = PARTS[name]()
        res[name + "_run_at"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    res["machine"] = dict(cpu=cpu_model(), python=platform.python_version())
    RESULTS.mkdir(exist_ok=True)
    path.write_text(json.dumps(res, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
