"""Stability stress suite (issue 5): how far the scheme can be pushed before it fails, and how
it fails.

    python -m benchmarks.stress            # the whole suite (about 20 min on 2 cores)
    python -m benchmarks.stress --quick    # the short set (what tests/test_stress.py runs)

Parts, each reporting any NaN/Inf, fluid that crossed a wall, the mass (fluid particle count,
each of mass rho0 dr^2), the kinetic energy and the CG iterations:

- ``still``: the still tank (1 m x 0.5 m, dr = 0.02) for 20 s (the projection operator 3 s),
  per PPE operator; kinetic energy
  against time, normalised by M g H (the potential-energy scale of the column).
- ``jitter``: the same tank with the initial fluid positions jittered by up to 0.2 dr
  (uniform in each component, fixed seed).
- ``cfl``: the collapse of Martin & Moyce (a/dr = 10) to t = 0.3 s with the CFL factor of
  eq. (10) raised until the run stops; the largest stable factor per scheme option.
- ``dtype``: the collapse in float32 against float64 (front difference, wall time ratio).
- ``long``: the hump dam break (dr = h0/5) over the paper's 9.5 s.

A run that fails must stop with `SimulationError` naming the step, the time and the cause, and
keep its last good state (finite): every failure recorded here says whether it did.
Writes benchmarks/results/stress.json (and stress.png with the still-water energies).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent / "results"

from jisph._stress import (collapse, diagnose as _diagnose, dtype_compare,  # noqa: E402,F401
                           jittered, still_tank)


# the still tank's scheme (`jisph.still_tank`), spelled out so the rows do not follow its defaults
KERNEL = {"laplacian": "projection", "free_surface": "kernel", "projection_stabilisation": 1e-3,
          "dummy_pressure": "copy", "wall_source": "full"}

OPTIONS = {
    "brookshaw (default)": {},
    "projection": {"laplacian": "projection", "free_surface": "smooth",
                   "dummy_pressure": "copy", "wall_source": "full"},
    "mixed source": {"source": "mixed"},
    "hard surface rule": {"free_surface": "hard"},
}


def cfl_ladder(cfls=(0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.5), t_end=0.3, options=None):
    """Largest CFL factor at which the collapse reaches `t_end`, per scheme option.

    The neighbour-list guard (`SceneConfig.max_step_displacement`, 0.25 dr by default, with a
    skin of 0.6 dr) stops any run whose fastest particle moves more than 0.25 dr in a step,
    i.e. CFL > 0.25 once the front outruns u_ref. To measure the scheme rather than the guard,
    the ladder widens both with the factor (displacement 1.2 cfl dr, skin 2.5 cfl dr, never
    below the defaults): the list then still covers every pair.
    """
    from jisph._step import SceneConfig

    default_skin = SceneConfig.skin
    out = {}
    for name, cfg in (options or OPTIONS).items():
        runs = []
        for c in cfls:
            guard = dict(max_step_displacement=max(0.25, 1.2 * c), skin=max(default_skin, 2.5 * c))
            r = collapse(t_end=t_end, cfl=c, **cfg, **guard)
            runs.append({k: r[k] for k in ("cfl", "stopped", "steps", "wall_s", "finite",
                                           "crossed_wall", "front_over_a", "cg_mean",
                                           "last_good_state_finite")})
            print(f"  cfl {name:22s} {c:4.2f}: {r['stopped'] or 'ok'} ({r['steps']} steps, "
                  f"{r['wall_s']:.1f} s)", flush=True)
            if r["stopped"]:
                break
        ok = [r["cfl"] for r in runs if not r["stopped"] and not r["crossed_wall"]]
        out[name] = dict(runs=runs, largest_stable=max(ok) if ok else None)
    return out


def long_dam_break(dr=0.05, t_end=9.5):
    import jisph

    case = jisph.load_case("ozmen_cagatay_2014", dr=dr, t_end=t_end)
    res = jisph.simulate(case, raise_on_stop=False)
    sim = res.simulation
    g = case["geometry"]
    d = _diagnose(res.scene, sim, (g["x_start"], g["x_end"] + 10.0, -1.0))
    d.update(dr=dr, t_end=t_end, wall_s=res.wall_time, stopped=None if res.error is None
             else str(res.error), outflow_m2=float(res.outflow[-1]), lost=int(res.lost[-1]),
             n_active_end=int(np.sum(np.asarray(sim.state.active)
                                     & (np.asarray(sim.state.kind) == 0))),
             mass_accounted=bool(d["n_fluid"] == d["n_fluid_start"]),
             last_good_state_finite=d["finite"])
    return d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", default=None,
                    help="parts: still jitter cfl dtype long")
    args = ap.parse_args(argv)
    parts = args.only or ["still", "jitter", "cfl", "dtype", "long"]
    T = 1.0 if args.quick else 20.0
    res = {"meta": dict(machine=platform.platform(), cpus=os.cpu_count(),
                        date=time.strftime("%Y-%m-%d %H:%M"), quick=args.quick)}
    path = OUT / ("stress_quick.json" if args.quick else "stress.json")
    if path.exists() and args.only:
        res = json.loads(path.read_text()) | {"meta": res["meta"]}
    t0 = time.perf_counter()
    if "still" in parts:
        res["still"] = {}
        # the projection operator with rule (11) costs about 10x per simulated second: a
        # shorter run; the still tank's scheme (kernel surface, eps 1e-3) needs ~10 CG
        # iterations and runs the whole time
        for name, cfg, t in (("brookshaw (default)", {"laplacian": "brookshaw"}, T),
                             ("projection", {"laplacian": "projection", "free_surface": "smooth",
                                             "projection_stabilisation": 0.0}, min(T, 3.0)),
                             ("projection, kernel surface (the still tank's default)", KERNEL,
                              T)):
            print(f"still tank {t} s, {name}", flush=True)
            res["still"][name] = still_tank(t_end=t, **cfg)
    if "jitter" in parts:
        print("jittered still tank", flush=True)
        res["jitter"] = still_tank(t_end=min(T, 5.0), jitter=0.2, laplacian="brookshaw")
        res["jitter_kernel"] = still_tank(t_end=min(T, 5.0), jitter=0.2, **KERNEL)
    if "cfl" in parts:
        print("CFL ladder", flush=True)
        res["cfl"] = cfl_ladder(t_end=0.1 if args.quick else 0.3)
    if "dtype" in parts:
        print("float32 vs float64", flush=True)
        res["dtype"] = dtype_compare(t_end=0.1 if args.quick else 0.3)
    if "long" in parts:
        print("long dam break", flush=True)
        res["long"] = long_dam_break(t_end=2.0 if args.quick else 9.5)
    res["meta"]["wall_s"] = time.perf_counter() - t0
    res["meta"]["load_average_at_end"] = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    path.write_text(json.dumps(res, indent=1, default=float))
    if "still" in res:
        _plot(res, path.with_suffix(".png"))
    print(f"-> {path}")


def _plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in res["still"].items():
        ax.semilogy(r["time"], np.maximum(r["ke_over_MgH"], 1e-16), label=name)
    if "jitter" in res:
        r = res["jitter"]
        ax.semilogy(r["time"], np.maximum(r["ke_over_MgH"], 1e-16), "--",
                    label="brookshaw, jitter 0.2 dr")
    if "jitter_kernel" in res:
        r = res["jitter_kernel"]
        ax.semilogy(r["time"], np.maximum(r["ke_over_MgH"], 1e-16), "--",
                    label="projection, kernel surface, jitter 0.2 dr")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("kinetic energy / (M g H)")
    ax.set_title("still tank 1 m x 0.5 m, dr = 0.02 m")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
