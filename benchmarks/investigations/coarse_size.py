"""The PPE preconditioner re-measured in moving flows (issue 30): Jacobi against the two-level
preconditioner at several coarse sizes, on the cases' own flows.

For each case: the case at its own resolution is run with the default scheme to a time in its
flowing phase (the collapse well under way); from that state, one `Simulation` per variant
(`SceneConfig.preconditioner` and `coarse_size`) advances the same window, alternated over
rounds in one process (compilation excluded: each variant is compiled by a first short
advance before the rounds). Reported per variant: wall time per step, CG iterations per
step, and the largest position difference to the Jacobi run at the window's end (the
variants solve the same system to the same tolerance, so that difference is CG's tolerance
carried through the window, not a change of scheme).

    python -m benchmarks.investigations.coarse_size [--only CASE ...] [--rounds 2]

Writes benchmarks/results/coarse_size.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import time
import warnings

import numpy as np

import jisph
from jisph._step import uses_two_level
from jisph._pressure import coarse_layout

OUT = pathlib.Path(__file__).resolve().parents[1] / "results" / "coarse_size.json"
# case: (overrides, flowing time t0 (s), window length (s))
CASES = {
    "martin_moyce_1952": ({"resolution.dr": 0.0028575}, 0.1, 0.02),
    "ozmen_cagatay_2014/h0_10": ({}, 1.0, 0.1),
    "koshizuka_1995": ({}, 0.10, 0.02),
    "buchner_2002": ({"resolution.dr": 0.015}, 0.5, 0.05),
    "cadam_bump": ({}, 2.0, 0.3),
    "spheric_test5": ({}, 0.2, 0.03),
    "stoker_1957": ({}, 0.3, 0.05),
    "ozmen_cagatay_2014": ({"resolution.dr": 0.0125}, 1.0, 0.1),
    "martin_moyce_1952/a_40": ({"resolution.dr": 0.00142875}, 0.1, 0.01),
    "soares_frazao_2002": ({}, 1.0, 0.03),
}
VARIANTS = [("jacobi", 512), ("two_level", 32), ("two_level", 64), ("two_level", 128),
            ("two_level", 256), ("two_level", 512)]


def label(v):
    return "jacobi" if v[0] == "jacobi" else f"two_level/{v[1]}"


def run_case(name, over, t0, window, rounds):
    scene = jisph.load_case(name.split("/")[0], **over).build()
    # the flowing state, reached with a cheap coarse level (any preconditioner reaches it to
    # CG's tolerance)
    base = jisph.Simulation(dataclasses.replace(scene.config, preconditioner="two_level",
                                                coarse_size=64), scene.spec, scene.state,
                            scene.params)
    base.advance(t0)
    state = base.state
    n = int(state.position.shape[0])
    sims = {}
    for v in VARIANTS:
        config = dataclasses.replace(scene.config, preconditioner=v[0], coarse_size=v[1])
        sim = jisph.Simulation(config, scene.spec, state, scene.params)
        sim.advance(t0 + 1e-4)  # compile
        sims[label(v)] = (config, sim)
    out = dict(case=name, over=over, n=n, t0=t0, window=window, variants={})
    for r in range(rounds):
        for key, (config, sim) in sims.items():
            sim.state = state  # the same start for every variant and round
            s0, h0 = sim.steps, len(sim.history["cg_iterations"])
            tic = time.perf_counter()
            sim.advance(t0 + window)
            wall = time.perf_counter() - tic
            steps = sim.steps - s0
            rec = out["variants"].setdefault(key, dict(wall_per_step=[], cg=None, steps=None))
            rec["wall_per_step"].append(wall / steps)
            rec["cg"] = float(np.mean(sim.history["cg_iterations"][h0:]))
            rec["steps"] = int(steps)
            rec["position"] = np.asarray(sim.state.position)
            if key != "jacobi":
                side, n_agg = coarse_layout(n, config.coarse_size, config.dr)
                rec["aggregate_side_dr"] = side / config.dr
                rec["n_agg"] = n_agg
            print(name, r, key, f"{1e3 * wall / steps:.1f} ms/step", f"cg {rec['cg']:.1f}",
                  flush=True)
    ref = out["variants"]["jacobi"].pop("position")
    for key, rec in out["variants"].items():
        if "position" in rec:
            rec["max_position_diff_dr"] = float(np.max(np.abs(rec.pop("position") - ref))
                                                / scene.config.dr)
        rec["best_ms_per_step"] = 1e3 * min(rec["wall_per_step"])
    out["auto_two_level"] = bool(uses_two_level(scene.config, n))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    results = json.loads(OUT.read_text())["cases"] if OUT.exists() else {}
    for name in args.only or list(CASES):
        over, t0, window = CASES[name]
        results[name] = run_case(name, over, t0, window, args.rounds)
        OUT.write_text(json.dumps(dict(machine=f"{platform.node()}, {platform.machine()}",
                                       date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                                       cases=results), indent=1))
    for name, res in results.items():
        line = ", ".join(f"{k} {v['best_ms_per_step']:.1f} ms ({v['cg']:.0f} it)"
                         for k, v in res["variants"].items())
        print(f"{name} (n = {res['n']}): {line}")


if __name__ == "__main__":
    main()
