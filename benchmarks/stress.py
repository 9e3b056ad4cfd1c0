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
import dataclasses
import json
import math
import os
import pathlib
import platform
import time

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent / "results"


def jittered(scene, amplitude: float, seed: int = 0):
    """`scene` with its fluid positions moved by up to `amplitude`·dr in x and y (uniform)."""
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    x = np.asarray(scene.state.position).copy()
    fl = np.asarray(scene.state.kind) == 0
    x[fl] += rng.uniform(-amplitude, amplitude, size=(int(fl.sum()), 2)) * scene.config.dr
    state = scene.state.replace(position=jnp.asarray(x, scene.state.position.dtype))
    return dataclasses.replace(scene, state=state)


def _diagnose(scene, sim, box):
    """NaN, wall crossing (fluid beyond the wall particle lines `box` = (x0, x1, y0)), mass,
    CG, the state's energy."""
    st = sim.state
    x, u = np.asarray(st.position), np.asarray(st.velocity)
    kind, act = np.asarray(st.kind), np.asarray(st.active)
    fl = (kind == 0) & act
    x0, x1, y0 = box
    xf = x[fl]
    crossed = int(np.sum((xf[:, 0] < x0) | (xf[:, 0] > x1) | (xf[:, 1] < y0)))
    m = float(scene.params.rho0) * scene.config.dr ** 2
    its = np.asarray(sim.history["cg_iterations"])
    return dict(finite=bool(np.all(np.isfinite(x)) and np.all(np.isfinite(u))
                            and np.all(np.isfinite(np.asarray(st.pressure)))),
                crossed_wall=crossed, n_fluid=int(np.sum(kind == 0)),
                n_fluid_start=int(np.sum(np.asarray(scene.state.kind) == 0)),
                kinetic_energy=float(0.5 * m * np.sum(u[fl] ** 2)),
                v_max=float(np.sqrt(np.max(np.sum(u[fl] ** 2, axis=1)))) if fl.any() else 0.0,
                cg_mean=float(its.mean()) if its.size else None,
                cg_max=int(its.max()) if its.size else None, cg_failures=int(sim.cg_failures),
                steps=int(sim.steps), t=float(st.time))


def still_tank(t_end=20.0, jitter=0.0, every=0.1, seed=0, dr=0.02, **config):
    """The still tank to `t_end`: energies every `every` s and the final diagnostics."""
    import jisph

    depth, length = 0.5, 1.0
    scene = jisph.still_tank(length=length, depth=depth, dr=dr, **config)
    if jitter:
        scene = jittered(scene, jitter, seed)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=128)
    m_total = float(scene.params.rho0) * dr * dr * int(np.sum(np.asarray(scene.state.kind) == 0))
    scale = m_total * 9.81 * depth  # M g H
    box = (-0.5 * dr, length + 0.5 * dr, -0.5 * dr)  # the wall particle lines
    t_s, ke, vmax = [0.0], [_diagnose(scene, sim, box)["kinetic_energy"] / scale], []
    stop = None
    t0 = time.perf_counter()
    try:
        for t in np.arange(every, t_end + 1e-9, every):
            sim.advance(float(t))
            d = _diagnose(scene, sim, box)
            t_s.append(float(t))
            ke.append(d["kinetic_energy"] / scale)
            vmax.append(d["v_max"])
    except jisph.SimulationError as e:
        stop = str(e)
    out = _diagnose(scene, sim, box)
    out.update(t_end=t_end, jitter_dr=jitter, config=config, wall_s=time.perf_counter() - t0,
               stopped=stop, time=t_s, ke_over_MgH=ke, v_max_series=vmax,
               ke_max_over_MgH=float(np.max(ke)), v_max_over_sqrt_gH=float(
                   np.max(vmax) / math.sqrt(9.81 * depth)) if vmax else 0.0,
               last_good_state_finite=out["finite"])
    return out


def collapse(t_end=0.3, a_over_dr=10, cfl=0.1, dtype="float64", **config):
    """The Martin & Moyce column (a = 0.05715 m) to `t_end`: the front and the diagnostics."""
    import jax.numpy as jnp

    import jisph
    from jisph._scenes import front_position

    a = 0.05715
    dr = a / a_over_dr
    tank = 15 * a
    params = jisph.Params.create(cfl=cfl, u_ref=math.sqrt(9.81 * 2 * a),
                                 dtype=jnp.float64 if dtype == "float64" else jnp.float32)
    scene = jisph.column_collapse(a=a, dr=dr, tank_length=tank, params=params, dtype=dtype,
                                  **config)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=128)
    stop = None
    t0 = time.perf_counter()
    try:
        sim.advance(t_end)
    except jisph.SimulationError as e:
        stop = str(e)
    out = _diagnose(scene, sim, (-0.5 * dr, tank + 0.5 * dr, -0.5 * dr))  # the wall lines
    out.update(cfl=cfl, dtype=dtype, a_over_dr=a_over_dr, config=config,
               wall_s=time.perf_counter() - t0, stopped=stop,
               front_over_a=front_position(sim.state, dr) / a, rejected=sim.rejected,
               last_good_state_finite=out["finite"])
    return out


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


def dtype_compare(t_end=0.3):
    r64 = collapse(t_end=t_end, dtype="float64")
    r32 = collapse(t_end=t_end, dtype="float32")
    return dict(float64=r64, float32=r32,
                front_difference_over_a=abs(r64["front_over_a"] - r32["front_over_a"]),
                wall_ratio_32_over_64=r32["wall_s"] / r64["wall_s"])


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
