"""PySPH 1.0b2 `dam_break_2d` at a chosen spacing, scheme and thread count; front position to JSON.

Runs in the PySPH virtualenv (benchmarks/peer/setup.sh):

    benchmarks/peer/.venv-pysph/bin/python benchmarks/peer/pysph_dam_break.py \
        --scheme sisph --dx 0.016393 --tf 0.55 --threads 2 --out run.json [--dt 1e-3]

Two fixes over the example as shipped, both traps of pysph 1.0b2:
  * `create_particles` uses the module-level `h = 1.3 * 0.03` and `m = 0.03**2 * rho0` whatever
    `--dx` says; here they are set from the spacing (h = hdx dx, m = rho0 dx^2) before the
    particles are made.
  * its `sisph` branch passes `dt = 0.125 h / vref` to `configure_solver`, which the next
    `configure_solver(**kw)` call (without dt) replaces by a new Solver with the default
    dt = 1e-3. Here the time step is always set explicitly (pysph's `--timestep`), by default to
    the value each branch of the example intends (wcsph 0.125 h/c0 and iisph 1.25 h/c0, both
    adaptive as in the example; sisph 0.125 h/vref, fixed), or to `--dt`. The dt actually used
    in every step is recorded (min/mean/max, steps).

The front is max x of the fluid particles + dx/2, measured from the left wall face x = dx/2
(halfway between the innermost wall row at x = 0 and the first fluid row at x = dx), i.e.
simply max x; recorded after every step. Wall time: `setup_s` (parsing, particle creation and
PySPH's code generation/compilation, cached in ~/.pysph between runs) and `solve_s` (the time
loop only).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scheme", choices=("sisph", "iisph", "wcsph"), required=True)
    ap.add_argument("--dx", type=float, required=True)
    ap.add_argument("--tf", type=float, required=True, help="final time (s)")
    ap.add_argument("--threads", type=int, default=1,
                    help="1: serial build; >1: --openmp with OMP_NUM_THREADS=threads")
    ap.add_argument("--dt", type=float, default=None,
                    help="time step (s); default: the one the example intends for the scheme")
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--workdir", default=None, help="PySPH output directory")
    ap.add_argument("--snap-dT", type=float, default=0.1,
                    help="save fluid positions every snap-dT of T = t sqrt(2 g / a_eff) "
                         "(to <out>.npz, for the largest-cluster front of compare.py)")
    args = ap.parse_args(argv)

    # OpenMP reads OMP_NUM_THREADS when its runtime loads (with the compiled extension)
    os.environ["OMP_NUM_THREADS"] = str(max(1, args.threads))

    import numpy as np
    import pysph
    import pysph.examples.dam_break_2d as db
    from pysph.examples.dam_break_2d import DamBreak2D

    sys.path.insert(0, str(HERE))
    import peer_geometry as pg

    hdx = 1.3  # the example's default --hdx
    h = hdx * args.dx
    intended = dict(wcsph=0.125 * h / db.co, iisph=0.125 * 10 * h / db.co,
                    sisph=0.125 * h / db.vref)
    dt = intended[args.scheme] if args.dt is None else float(args.dt)
    record = dict(t=[], dt=[], xmax=[])
    geo = pg.lattice(args.dx)
    snap_every = args.snap_dT / pg.t_scale(geo["a_eff"])  # in s
    snaps = dict(t=[], x=[], y=[])

    class PeerDamBreak(DamBreak2D):
        def consume_user_options(self):
            super().consume_user_options()
            # pysph 1.0b2's create_particles reads these module globals (those of dx = 0.03)
            db.h = self.h
            db.m = self.dx ** 2 * db.ro

        def post_step(self, solver):
            # called after the step, before solver.t is advanced
            fluid = self.particles[0]
            record["t"].append(solver.t + solver.dt)
            record["dt"].append(solver.dt)
            record["xmax"].append(float(np.max(fluid.x)))
            t_end = solver.t + solver.dt
            if t_end >= len(snaps["t"]) * snap_every - 1e-12 or t_end >= args.tf - 1e-9:
                snaps["t"].append(t_end)
                snaps["x"].append(np.array(fluid.x, dtype=np.float32))
                snaps["y"].append(np.array(fluid.y, dtype=np.float32))

    workdir = pathlib.Path(args.workdir or (HERE / "pysph_runs" / pathlib.Path(args.out).stem))
    workdir.mkdir(parents=True, exist_ok=True)
    argv_app = ["--scheme", args.scheme, "--dx", repr(args.dx), "--tf", repr(args.tf),
                "--timestep", repr(dt), "--disable-output", "-q", "-d", str(workdir),
                "--max-steps", str(10 ** 9)]
    if args.threads > 1:
        argv_app.append("--openmp")

    wall0 = time.perf_counter()
    app = PeerDamBreak()
    app.setup(argv_app)
    fluid, boundary = app.particles[0], app.particles[1]
    assert fluid.name == "fluid" and boundary.name == "boundary"
    checks = dict(h_fluid=float(fluid.h[0]), m_fluid=float(fluid.m[0]),
                  h_boundary=float(boundary.h[0]), m_boundary=float(boundary.m[0]),
                  expected_h=h, expected_m=args.dx ** 2 * db.ro,
                  solver_dt_before_solve=float(app.solver.dt),
                  adaptive_timestep=bool(app.solver.adaptive_timestep))
    if not (abs(checks["h_fluid"] - h) < 1e-12 and abs(checks["m_fluid"] - checks["expected_m"])
            < 1e-9 * checks["expected_m"]):
        raise SystemExit(f"particle h/m not set from the spacing: {checks}")
    x0 = np.asarray(fluid.x).copy()
    snaps["t"].append(0.0)
    snaps["x"].append(np.array(fluid.x, dtype=np.float32))
    snaps["y"].append(np.array(fluid.y, dtype=np.float32))
    setup_s = time.perf_counter() - wall0
    t0 = time.perf_counter()
    app.solve()
    solve_s = time.perf_counter() - t0

    x_face = geo["wall_face_x"]
    front = np.asarray(record["xmax"]) + 0.5 * args.dx - x_face
    dts = np.asarray(record["dt"])
    finite = bool(np.all(np.isfinite(fluid.x)) and np.all(np.isfinite(fluid.y)))
    out = dict(
        code="pysph", version=getattr(pysph, "__version__", "1.0b2"), scheme=args.scheme,
        threads=args.threads, openmp=args.threads > 1,
        omp_num_threads=os.environ.get("OMP_NUM_THREADS"),
        dx=args.dx, hdx=hdx, h=h, n_fluid=int(fluid.get_number_of_particles()),
        n_boundary=int(boundary.get_number_of_particles()),
        n_particles=int(fluid.get_number_of_particles() + boundary.get_number_of_particles()),
        dt_requested=dt, dt_intended_by_example=intended[args.scheme],
        dt_min=float(dts.min()), dt_mean=float(dts.mean()), dt_max=float(dts.max()),
        dt_first=float(dts[0]), steps=int(len(dts)), tf=float(app.solver.t),
        setup_s=setup_s, solve_s=solve_s, wall_s=setup_s + solve_s,
        front_x0=float(x0.max() + 0.5 * args.dx - x_face), finite=finite,
        fluid_x_range=[float(np.min(fluid.x)), float(np.max(fluid.x))],
        fluid_y_range=[float(np.min(fluid.y)), float(np.max(fluid.y))],
        checks=checks, geometry=geo,
        # per-step series, thinned to at most ~2000 points (every k-th step plus the last)
        t=[], front=[],
    )
    k = max(1, len(dts) // 2000)
    idx = list(range(0, len(dts), k))
    if idx[-1] != len(dts) - 1:
        idx.append(len(dts) - 1)
    out["t"] = [float(record["t"][i]) for i in idx]
    out["front"] = [float(front[i]) for i in idx]
    snap_file = pathlib.Path(args.out).with_suffix(".npz")
    np.savez_compressed(snap_file, t=np.asarray(snaps["t"]), x=np.stack(snaps["x"]),
                        y=np.stack(snaps["y"]), wall_face_x=x_face, dx=args.dx)
    out["snapshots"] = str(snap_file)
    pathlib.Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k not in ("t", "front", "geometry")}))


if __name__ == "__main__":
    main()
