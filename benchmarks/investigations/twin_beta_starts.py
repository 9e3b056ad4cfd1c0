"""The notebook's twin experiment in β at its full size, from several starts, and the loss
landscape it descends (issue 31: Gauss-Newton should reach the true β within 0.005 from three
starts).

The scene and the observations are those of `notebooks/calibrate_beta.ipynb` at full size: a
column collapse a = 0.05 m, a/dr = 10, fixed steps of 0.075 dr, levels every 2 dr at 0.04,
0.08 and 0.12 s of the truth β = 0.94, μ = 0.1 Pa·s. For each surface-ramp width ε
(`Params.surface_width`, truth and model alike) it samples the loss at β = 0.86 … 0.98 in steps
of 0.005 (with the particles inside the ramp and the classification changes of each rollout)
and runs Gauss-Newton (12 evaluations) from each start, with forward-mode tangents ("none")
or secants over steps h in θ (D16: `--secant none,0.5 --secant-scheme central`).

    python -m benchmarks.investigations.twin_beta_starts [--eps 0.01,0.05] [--starts 0.86,0.9,0.97]
        [--secant none,0.3,0.5] [--secant-scheme forward|central] [--no-landscape]

Writes `benchmarks/results/twin_beta_starts.json` (about 3 min per ε on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jisph  # noqa: E402
from jisph import _calibrate as C  # noqa: E402

A, BETA_TRUE, MU = 0.05, 0.94, 0.1
DR, T_END = A / 10, 0.12
DT = 0.075 * DR
OUT = pathlib.Path(__file__).resolve().parents[1] / "results" / "twin_beta_starts.json"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eps", default="0.01,0.05")
    ap.add_argument("--starts", default="0.86,0.9,0.97")
    ap.add_argument("--secant", default="",
                    help="comma-separated secant steps h in θ (D16) to run Gauss-Newton with, "
                         "besides forward mode ('none'); e.g. 'none,0.3'")
    ap.add_argument("--secant-scheme", default="forward", choices=("forward", "central"))
    ap.add_argument("--no-landscape", action="store_true",
                    help="skip the loss landscape (keep the one already in the output file)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A)
    stations = np.arange(0.5 * DR, 4 * A, 2 * DR)
    times = np.linspace(T_END / 3, T_END, 3)
    t_obs, x_obs = np.repeat(times, len(stations)), np.tile(stations, len(times))
    out = dict(scene=dict(a=A, dr=DR, t_obs=times.tolist(), dt=DT, beta_true=BETA_TRUE, mu=MU,
                          free_surface=scene.config.free_surface),
               machine=platform.processor() or platform.machine(), runs={})
    for eps in (float(e) for e in args.eps.split(",")):
        truth = scene.params.replace(beta=jnp.asarray(BETA_TRUE), mu=jnp.asarray(MU),
                                     surface_width=jnp.asarray(eps))
        measure = C.Rollout(scene, t_obs, x_obs, params=truth, dt_max=DT)
        obs, _ = measure.run(truth)
        landscape = []
        for b in ([] if args.no_landscape else np.arange(0.86, 0.9801, 0.005)):
            lv, info = measure.run(truth.replace(beta=jnp.asarray(b)))
            landscape.append(dict(beta=round(float(b), 4),
                                  loss=float(np.mean((np.asarray(lv) - obs) ** 2)),
                                  flipped=int(np.sum(info.n_flipped)),
                                  partial_max=int(np.max(info.n_partial))))
        secants = {}
        for sec in (args.secant or "none").split(","):
            h = None if sec == "none" else float(sec)
            key = sec if h is None else f"{args.secant_scheme} {h:g}"
            starts = {}
            for b0 in (float(s) for s in args.starts.split(",")):
                obj = C.Objective(scene, (t_obs, x_obs, obs),
                                  truth.replace(beta=jnp.asarray(b0)), parameters=("beta",),
                                  checkpoint="sqrt", rollout_kwargs={"dt_max": DT},
                                  secant_step=h, secant=args.secant_scheme)
                t0 = time.perf_counter()
                r = obj.calibrate("gauss-newton", steps=12, progress=False)
                starts[b0] = dict(beta=r.values["beta"], error=r.values["beta"] - BETA_TRUE,
                                  misfit_before_m=r.misfit_before,
                                  misfit_after_m=r.misfit_after, rollouts=r.evaluations,
                                  wall_s=time.perf_counter() - t0,
                                  betas=[float(v) for v in r.value_history["beta"]])
                print(f"eps {eps}, secant {key}: beta {b0} -> {r.values['beta']:.4f} "
                      f"({r.evaluations} evaluations, {time.perf_counter() - t0:.0f} s)",
                      flush=True)
            secants[key] = starts
        run = dict(n_steps=measure.n_steps, landscape=landscape, starts=secants.get("none"),
                   secant_starts={k: v for k, v in secants.items() if k != "none"})
        out["runs"][str(eps)] = run
    path = pathlib.Path(args.out)
    if args.no_landscape and path.exists():  # keep what an earlier run measured
        old = json.loads(path.read_text())
        for eps, run in out["runs"].items():
            prev = old.get("runs", {}).get(eps, {})
            run["landscape"] = prev.get("landscape", [])
            run["starts"] = run["starts"] or prev.get("starts")
            run["secant_starts"] = {**prev.get("secant_starts", {}), **run["secant_starts"]}
        old["runs"].update(out["runs"])
        out = old
    path.write_text(json.dumps(out, indent=1))
    print(f"-> {path}")


if __name__ == "__main__":
    main()
