"""SPHERIC Test 5 with the gate lifted (`geometry.gate`) against the water released at once, and
how the reading of the level from the particles changes the error against the profiles.

Variants at one spacing (default the case's, dr = 3.8 mm):
- "none": the case as it is (the gate removed at once);
- "gate": the gate lifted at 1.5 m/s by 0.2 m, with `solver.clamp_negative_pressure = true`
  (without the clamp the run blows up: fluid is pulled up the rising gate's faces).

For each: the eq.-(22) error of `Result.level` against the measured profiles (mean, and per
snapshot), the bore fronts (`_validate.bore_analysis`), and the error of three readings of
the level from the particles at the snapshot times, at the measured points:
- "top": `measure_level` (the highest particle within dr, + dr/2), as every run reads it;
- "filtered": the same without particles that have fewer than two fluid neighbours within
  1.5 dr (droplets);
- "kernel": the highest point of the column where the kernel sum Σ_j W(x − x_j) dr² reaches
  0.5 (a full lattice gives 1, a lone particle 0.32).

    python -m benchmarks.investigations.spheric_gate [--dr 0.0038]

Writes `benchmarks/results/spheric_gate.json` (about 15 min at 3.8 mm, 4 min at 7.6 mm).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time
import warnings

import numpy as np

RESULTS = pathlib.Path(__file__).resolve().parent.parent / "results"
GATE = {"x": 0.38, "height": 0.17, "speed": 1.5, "lift": 0.2}
VARIANTS = {"none": {}, "gate": {"geometry.gate": GATE, "solver.clamp_negative_pressure": True}}


def level_top(pos, xs, dr):
    from jisph._run import measure_level

    n = len(pos)
    return measure_level(pos, np.zeros(n, int), np.ones(n, bool), xs, dr)


def level_filtered(pos, xs, dr):
    from scipy.spatial import cKDTree

    count = np.array([len(n) - 1 for n in cKDTree(pos).query_ball_point(pos, 1.5 * dr)])
    return level_top(pos[count >= 2], xs, dr)


def level_kernel(pos, xs, dr, h_over_dr=1.2, threshold=0.5):
    from scipy.spatial import cKDTree

    from jisph import _kernels as K

    h = h_over_dr * dr
    tree = cKDTree(pos)
    ys = np.arange(0.0, pos[:, 1].max() + 2 * h, dr / 8)
    out = np.zeros(len(xs))
    for k, x in enumerate(xs):
        q = np.stack([np.full_like(ys, x), ys], 1)
        total = np.array([np.sum(K.w(np.linalg.norm(pos[n] - p, axis=1), h)) * dr * dr
                          if n else 0.0 for p, n in zip(q, tree.query_ball_point(q, 2 * h))])
        hit = np.nonzero(total >= threshold)[0]
        out[k] = ys[hit.max()] if len(hit) else 0.0
    return out


READINGS = dict(top=level_top, filtered=level_filtered, kernel=level_kernel)


def run(name, dr):
    import jisph
    from jisph._validate import compare, data_points

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = jisph.simulate("spheric_test5", raise_on_stop=False,
                           **({} if dr is None else {"dr": dr}), **VARIANTS[name])
    wall = time.perf_counter() - t0
    cmp = compare(r)[0]
    entry = r.case["outputs"]["data"][0]
    t, x, meas = data_points(r.case, entry, float(r.t[-1]))
    readings = {k: [] for k in READINGS}
    for tt in np.unique(t):
        snap = r.snapshots[min(r.snapshots, key=lambda v: abs(v - tt))]
        fluid = (np.asarray(snap["kind"]) == 0) & np.asarray(snap["active"])
        pos = np.asarray(snap["position"])[fluid]
        m = t == tt
        for k, fn in READINGS.items():
            readings[k].append(np.abs(fn(pos, x[m], r.case.dr) - meas[m]) / meas[m])
    return dict(variant=name, settings={k: v for k, v in VARIANTS[name].items()},
                dr=r.case.dr, wall_s=wall, steps=int(r.simulation.steps),
                stopped=str(r.error) if r.error else None,
                mean=cmp["mean"], max=cmp["max"], n=cmp["n"],
                bore=dict(error_ahead=cmp["bore"]["error_ahead"],
                          error_behind=cmp["bore"]["error_behind"],
                          snapshots=cmp["bore"]["rows"]),
                readings={k: dict(mean=float(np.concatenate(v).mean()),
                                  per_snapshot=[float(e.mean()) for e in v])
                          for k, v in readings.items()},
                snapshot_times=[float(v) for v in np.unique(t)])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dr", type=float, default=None, help="spacing (m); default the case's")
    args = ap.parse_args(argv)
    from .._common import cpu_model

    out = []
    for name in VARIANTS:
        out.append(run(name, args.dr))
        o = out[-1]
        print(name, f"dr {o['dr']:g}: mean {o['mean']:.3f} (readings "
              + ", ".join(f"{k} {v['mean']:.3f}" for k, v in o["readings"].items())
              + f"), {o['wall_s']:.0f} s, stopped: {o['stopped']}", flush=True)
    path = RESULTS / "spheric_gate.json"
    res = json.loads(path.read_text()) if path.exists() else {}
    res[f"dr={out[0]['dr']:g}"] = dict(runs=out, run_at=time.strftime("%Y-%m-%d %H:%M UTC",
                                                                      time.gmtime()))
    res["machine"] = dict(cpu=cpu_model(), python=platform.python_version())
    RESULTS.mkdir(exist_ok=True)
    path.write_text(json.dumps(res, indent=1, default=float))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
