"""jisph on PySPH's `dam_break_2d` geometry and spacing; front position over time to JSON.

Runs with the project's venv:

    .venv/bin/python benchmarks/peer/jisph_dam_break.py --dx 0.016393 --tf 0.55 --out run.json

The scene is `jisph._scenes.column_collapse(a=a_eff, height_ratio=H_eff/a_eff,
tank_length=4 - dx, dr=dx)` (see peer_geometry.py): the same fluid lattice as PySPH's, against
the left wall of a tank with the same inner length. The front (`front_position`: max x of the
fluid + dr/2 from the wall face) is sampled every `--dT` of T = t sqrt(2 g / a_eff), the
outputs of `jisph._validate.martin_moyce`.

Wall time: `wall_s` is the whole time loop, including JAX's compilation (in the first output
interval, and again after any table reallocation); `compile_estimate_s` is the first interval's
wall time less its steps at the mean cost of the later steps; `steady_s_per_sim_s` is the wall
time per simulated second over the intervals after the first.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent


def run(dx, tf, dT=0.1, chunk_steps=128, dtype="float64", progress=False, clamp=False,
        cfl=None):
    import numpy as np

    import jax
    import jisph
    from jisph._scenes import column_collapse, front_position

    sys.path.insert(0, str(HERE))
    import peer_geometry as pg

    geo = pg.lattice(dx)
    a, H, L = geo["a_eff"], geo["H_eff"], geo["tank_length"]
    params = None
    if cfl is not None:  # the defaults of column_collapse, but for the CFL factor
        params = jisph.Params.create(u_ref=math.sqrt(9.81 * H), cfl=cfl)
    scene = column_collapse(a=a, height_ratio=H / a, tank_length=L, dr=dx, dtype=dtype,
                            clamp_negative_pressure=clamp, params=params)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=chunk_steps)
    ts = pg.t_scale(a)
    T_end = tf * ts
    T_out = list(np.arange(dT, T_end - 1e-9, dT)) + [T_end]
    t_out, front, wall_at, steps_at = [0.0], [front_position(scene.state, dx)], [0.0], [0]
    fl0 = np.asarray(scene.state.kind) == 0
    snaps = [np.asarray(scene.state.position)[fl0].astype(np.float32)]
    t0 = time.perf_counter()
    for T in T_out:
        s = sim.advance(float(T) / ts)
        t_out.append(float(s.time))
        front.append(front_position(s, dx))
        wall_at.append(time.perf_counter() - t0)
        steps_at.append(sim.steps)
        act = np.asarray(s.active)[fl0]
        p = np.asarray(s.position)[fl0]
        snaps.append(np.where(act[:, None], p, np.nan).astype(np.float32))
        if progress:
            print(f"  T = {T:5.2f}  Z = {front[-1] / a:6.3f}  steps {sim.steps:6d}  "
                  f"wall {wall_at[-1]:7.1f} s", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    x = np.asarray(s.position)
    fl = (np.asarray(s.kind) == 0) & np.asarray(s.active)
    dts = np.asarray(sim.history["dt"])
    # steady cost: intervals after the first (which holds the first compilation)
    if len(steps_at) > 2 and steps_at[-1] > steps_at[1]:
        per_step = (wall_at[-1] - wall_at[1]) / (steps_at[-1] - steps_at[1])
        steady = (wall_at[-1] - wall_at[1]) / (t_out[-1] - t_out[1])
        compile_est = max(0.0, wall_at[1] - per_step * steps_at[1])
    else:
        per_step = wall / max(1, steps_at[-1])
        steady = wall / tf
        compile_est = None
    return dict(
        code="jisph", version=getattr(jisph, "__version__", "?"), scheme="isph (jisph default)",
        threads=os.cpu_count(), jax=jax.__version__, backend=jax.default_backend(),
        dtype=dtype, dx=dx, h=float(scene.params.h_over_dr) * dx,
        n_fluid=int(scene.geometry.n_fluid), n_particles=int(scene.state.n),
        n_boundary=int(scene.state.n - scene.geometry.n_fluid),
        dt_min=float(dts.min()), dt_mean=float(dts.mean()), dt_max=float(dts.max()),
        dt_first=float(dts[0]), cfl=float(scene.params.cfl), steps=int(sim.steps),
        tf=float(s.time), wall_s=wall, per_step_s=per_step, steady_s_per_sim_s=steady,
        compile_estimate_s=compile_est, traces=int(sim.trace_count),
        reallocations=len(sim.reallocations), lost=int(sim.lost),
        cg_mean=float(np.mean(sim.history["cg_iterations"])),
        cg_max=int(np.max(sim.history["cg_iterations"])),
        finite=bool(np.all(np.isfinite(x))),
        fluid_x_range=[float(x[fl, 0].min()), float(x[fl, 0].max())],
        fluid_y_range=[float(x[fl, 1].min()), float(x[fl, 1].max())],
        geometry=dict(geo, jisph_a=a, jisph_height_ratio=H / a, jisph_tank_length=L,
                      jisph_wall_height=1.2 * H),
        t=t_out, front=front, wall_at=wall_at, steps_at=steps_at,
    ), snaps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dx", type=float, required=True)
    ap.add_argument("--tf", type=float, required=True, help="final time (s)")
    ap.add_argument("--dT", type=float, default=0.1, help="output interval in T")
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--out", required=True)
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--clamp", action="store_true",
                    help="clamp negative pressures (SceneConfig.clamp_negative_pressure)")
    ap.add_argument("--cfl", type=float, default=None,
                    help="CFL factor of eq. (10) (default: Params' 0.1)")
    args = ap.parse_args(argv)
    out, snaps = run(args.dx, args.tf, dT=args.dT, dtype=args.dtype, progress=args.progress,
                     clamp=args.clamp, cfl=args.cfl)
    import numpy as np

    snap_file = pathlib.Path(args.out).with_suffix(".npz")
    snaps = np.stack(snaps)
    # wall face at x = 0 in jisph (wall line at -dr/2, first fluid row at +dr/2)
    np.savez_compressed(snap_file, t=np.asarray(out["t"]), x=snaps[..., 0], y=snaps[..., 1],
                        wall_face_x=0.0, dx=args.dx)
    out["snapshots"] = str(snap_file)
    pathlib.Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items()
                      if k not in ("t", "front", "geometry", "wall_at", "steps_at")}))


if __name__ == "__main__":
    main()
