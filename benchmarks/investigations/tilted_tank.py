"""Why still water falls over a sloped bed: the first step from rest in a tilted tank.

A 0.6 × 0.3 m tank (dr = 0.02, the still tank's scheme: projection, kernel free surface,
ε = 1e-3) rotated by θ, with water up to a horizontal surface. "aligned": the fluid lattice is
rotated with the walls, so only the free surface is a staircase; "axis": the lattice stays
axis-aligned and is cut by the tilted walls (what the channel builder does over a slope);
"packed": the axis lattice relaxed by `geo.pack` (ghost rows above the surface). Reported per
fill: the mean and median acceleration after one step from rest, in g, and the summation
density of the fluid more than 3 dr below the surface (walls included) against the lattice's.
With `--evolve T` (default 3 s; 0: off), the fills of the first angle and of 10° are also run
for T seconds, reporting the largest and median speed (the still tank's acceptance is
v_max < 1e-3 √(gH)).

    python -m benchmarks.investigations.tilted_tank [--angles 0 10 20] [--evolve 3]

Writes `benchmarks/results/tilted_tank.json`.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import platform
import time

import numpy as np

RESULTS = pathlib.Path(__file__).resolve().parent.parent / "results"


def scene(theta_deg: float, fill: str, dr: float = 0.02, length: float = 0.6,
          depth: float = 0.3):
    from jisph import _geometry as geo
    from jisph._scenes import Scene, _params, neighbor_spec
    from jisph._step import SceneConfig, initial_state

    config = SceneConfig(dr=dr, laplacian="projection", free_surface="kernel",
                         projection_stabilisation=1e-3)
    params = _params(None, depth, config.jdtype)
    th = math.radians(theta_deg)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    poly = geo.tank(length, 2 * depth, dr) @ rot.T
    level = depth * math.cos(th) + 0.5 * length * math.sin(th)
    if fill == "aligned":
        pts = geo.lattice_block(0.0, length, 0.0, 2 * depth, dr) @ rot.T
        pts = geo.clear_of_walls(pts[pts[:, 1] < level], [poly], dr)
    else:  # cell centres at spacing exactly dr, rows up to the level and 3 ghost rows above
        lo, hi = poly.min(0), poly.max(0)
        xs = lo[0] + (np.arange(int((hi[0] - lo[0]) / dr) + 1) + 0.5) * dr
        ys = lo[1] + (np.arange(int((level + 3 * dr - lo[1]) / dr) + 1) + 0.5) * dr
        grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        grid = geo.clear_of_walls(grid, [poly], dr)
        pts, ghosts = grid[grid[:, 1] < level], grid[grid[:, 1] >= level]
        if fill == "packed":
            solid = geo.build([poly], pts[:0], dr).position
            pts, _ = geo.pack(pts, solid, ghosts, [poly], dr)
    g = geo.build([poly], pts, dr)
    spec = neighbor_spec(g, params, config, headroom=0.5 * depth)
    return Scene(config, spec, g, params, initial_state(g, params, config))


def first_step(theta_deg: float, fill: str) -> dict:
    import jax.numpy as jnp

    from jisph._step import make_step

    sc = scene(theta_deg, fill)
    from jisph import Simulation
    sim = Simulation.from_scene(sc, chunk_steps=4)
    st = sim.state
    step = make_step(sim.config, sim.spec, sim.pair_capacity, solids=sim.solids)
    (s1, _, code), info = step((st, sim.nbrs, jnp.zeros((), jnp.int32)), sim.params,
                               st.time + 1e3)
    fluid = np.asarray(st.kind) == 0
    a = np.asarray(s1.velocity)[fluid] / float(s1.time - st.time) / 9.81
    size = np.linalg.norm(a, axis=1)
    rho = density_ratio(sc)
    return dict(theta_deg=theta_deg, fill=fill, n_fluid=int(fluid.sum()), code=int(code),
                mean_ax_g=float(a[:, 0].mean()), mean_ay_g=float(a[:, 1].mean()),
                median_g=float(np.median(size)), max_g=float(size.max()),
                cg_iterations=int(info.cg_iterations), rho_median=float(np.median(rho)),
                rho_p10=float(np.percentile(rho, 10)))


def density_ratio(sc):
    """ρ/ρ_lattice (summation density over every particle) of the fluid more than 3 dr below
    the highest fluid particle."""
    from scipy.spatial import cKDTree

    from jisph import _kernels as K

    x, kind, dr = sc.geometry.position, sc.geometry.kind, sc.geometry.dr
    h = float(sc.params.h_over_dr) * dr
    xf = x[kind == 0]
    deep = xf[xf[:, 1] < xf[:, 1].max() - 3 * dr]
    d, _ = cKDTree(x).query(deep, k=64, distance_upper_bound=2 * h)
    w = np.where(np.isfinite(d), np.asarray(K.w(np.where(np.isfinite(d), d, 0.0), h)), 0.0)
    return w.sum(axis=1) * dr * dr / float(K.lattice_density(float(sc.params.h_over_dr), 1.0))


def evolve(theta_deg: float, fill: str, t_end: float) -> dict:
    """Free run from rest: v_max and the median speed every 0.5 s."""
    sc = scene(theta_deg, fill)
    from jisph import Simulation
    sim = Simulation.from_scene(sc, chunk_steps=32)
    fluid = np.asarray(sim.state.kind) == 0
    out = dict(theta_deg=theta_deg, fill=fill, t=[], v_max=[], v_median=[])
    for t in np.arange(0.5, t_end + 1e-9, 0.5):
        sim.advance(float(t))
        speed = np.linalg.norm(np.asarray(sim.state.velocity)[fluid], axis=1)
        out["t"].append(float(t))
        out["v_max"].append(float(speed.max()))
        out["v_median"].append(float(np.median(speed)))
    out["v_max_over_sqrt_gH"] = out["v_max"][-1] / float(sc.params.u_ref)  # u_ref = √(gH)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--angles", type=float, nargs="+", default=[0.0, 10.0, 20.0])
    ap.add_argument("--evolve", type=float, default=3.0)
    args = ap.parse_args(argv)
    rows, runs = [], []
    t0 = time.time()
    for th in args.angles:
        for fill in ("aligned", "axis", "packed"):
            r = first_step(th, fill)
            rows.append(r)
            print(f"theta {th:4.1f} {fill:8s} n {r['n_fluid']:4d}: mean a ({r['mean_ax_g']:+.4f}, "
                  f"{r['mean_ay_g']:+.4f}) g, median {r['median_g']:.4f} g, max "
                  f"{r['max_g']:.3f} g; rho/rho_lat median {r['rho_median']:.3f}, p10 "
                  f"{r['rho_p10']:.3f}", flush=True)
    if args.evolve > 0:
        for th in sorted({args.angles[0], 10.0}):
            for fill in ("aligned", "packed"):
                r = evolve(th, fill, args.evolve)
                runs.append(r)
                print(f"theta {th:4.1f} {fill:8s} {args.evolve:g} s: v_max "
                      + " ".join(f"{v:.1e}" for v in r["v_max"]) + " m/s; median "
                      + " ".join(f"{v:.1e}" for v in r["v_median"]), flush=True)
    out = dict(machine=platform.platform(), when=time.strftime("%Y-%m-%d %H:%M"),
               wall_s=time.time() - t0, rows=rows, runs=runs)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "tilted_tank.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
