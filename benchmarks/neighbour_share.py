"""Share of neighbour maintenance in the step time of real flows (issue 2 benchmark).

`step_costs` times the stages on one state; this runs whole flows and counts the steps in
which jax-md really rebuilt its list (`StepInfo.rebuilt`). Over a window after the first
(compiling) chunk:

    share = (rebuilds · t_rebuild + (steps − rebuilds) · t_check) / wall

with t_rebuild and t_check timed in the same run on the run's own list (the capacities it ran
with), brought up to date at the final positions: the check of those positions, and a rebuild
after every particle moved 0.6 skin (median of 21 calls). (A list allocated afresh at the final
positions is not what the run paid for: jax-md sizes it from the final cells, 55 slots and 23
per cell against the run's 47 and 20 in the hump, a rebuild 2.1x dearer.) Scenes: Martin & Moyce
(a/dr = 20), the main job's hump (dr = 0.025) over its first 2 s, and dam breaks of the
`step_costs` family (a 1 m × 2 m column in a 4 m tank) of about 5k and 20k particles to t = 0.4
s, each at the given skins (jax-md ``dr_threshold``, in dr; the default is 0.6).

    python -m benchmarks.neighbour_share [--skins 0.6 0.8] [--only NAME ...] [--paired]

`--paired` times only the whole step: one simulation per skin, advanced in turn over the same
windows of simulated time, so that the machine's drift falls on every skin alike (serial runs on
this VM have differed by 30 % from one hour to the next).

Writes benchmarks/results/neighbour_share.json and .png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import time

import jax
import numpy as np

import jisph
from jisph import _neighbors as nb
from jisph._validate import A_MARTIN_MOYCE

from benchmarks._common import timings
from benchmarks.step_costs import scene_for

OUT = pathlib.Path(__file__).resolve().parent / "results"


def _column(n_particles, skin):
    return scene_for(n_particles, skin=skin)[0], 0.4


def _martin_moyce(skin):
    a = A_MARTIN_MOYCE
    return jisph.column_collapse(a=a, dr=a / 20, tank_length=15 * a, skin=skin), \
        4.0 / math.sqrt(2 * 9.81 / a)


def _hump(skin):
    case = jisph.load_case("ozmen_cagatay_2014", **{"solver.skin": skin})
    return case.build(), 2.0


SCENES = {
    "martin_moyce_a20": _martin_moyce,
    "hump_dr0.025": _hump,
    "column_5k": lambda skin: _column(5000, skin),
    "column_20k": lambda skin: _column(20000, skin),
}


def measure(name, skin):
    scene, t_end = SCENES[name](skin)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=64)
    sim.advance(0.02 * t_end)  # compiles; not in the window
    steps0, wall0 = sim.steps, sim.wall_time
    n_hist0 = len(sim.history["rebuilt"])
    sim.advance(t_end)
    steps, wall = sim.steps - steps0, sim.wall_time - wall0
    rebuilt = np.asarray(sim.history["rebuilt"][n_hist0:], bool)
    spec, x = sim.spec, sim.state.position
    upd = jax.jit(lambda nl, p: nb.update(spec, nl, p))
    # the run's own list brought up to date at the final positions (a rebuild if one was due),
    # then the same positions (a check only) and every particle moved 0.6 skin along x (a
    # rebuild)
    own = upd(sim.nbrs, x)
    assert not int(nb.error_bits(own))
    t_check = timings(upd, own, x, reps=21)[1]
    moved = x.at[:, 0].add(0.6 * spec.skin)
    t_rebuild = timings(upd, own, moved, reps=21)[1]
    assert not np.array_equal(np.asarray(upd(own, moved).reference_position),
                              np.asarray(own.reference_position))
    assert np.array_equal(np.asarray(upd(own, x).reference_position),
                          np.asarray(own.reference_position))
    r = int(rebuilt.sum())
    maint = r * t_rebuild + (steps - r) * t_check
    return dict(scene=name, skin_dr=skin, n_particles=int(sim.state.n),
                n_fluid=int(scene.geometry.n_fluid), t_end=t_end, steps=steps,
                rebuilds=r, steps_per_rebuild=steps / max(r, 1), wall_s=wall,
                step_ms=1e3 * wall / max(steps, 1), t_rebuild_ms=1e3 * t_rebuild,
                t_check_ms=1e3 * t_check, neighbour_slots=int(sim.nbrs.idx.shape[1]),
                cell_capacity=int(sim.nbrs.cell_list_capacity),
                reallocations=len(sim.reallocations), share=maint / wall)


def paired(name, skins, segments=8):
    """Wall time per step of the same flow at each skin, timed in alternation.

    One simulation per skin, each compiled first; then every skin in turn advances over the
    same window of simulated time (`segments` windows over the scene's t_end), so a drift of
    the machine's speed falls on all skins alike. Returns per-skin totals and the median of the
    per-window ratios of each skin's wall time to the first skin's."""
    sims, t_end = [], None
    for skin in skins:
        scene, t_end = SCENES[name](skin)
        from jisph import Simulation
        sim = Simulation.from_scene(scene, chunk_steps=64)
        sim.advance(0.02 * t_end)  # compiles; not timed
        sims.append(sim)
    walls = [[] for _ in skins]
    steps = [[] for _ in skins]
    for k in range(1, segments + 1):
        t = 0.02 * t_end + (0.98 * t_end) * k / segments
        for i, sim in enumerate(sims):
            s0, w0 = sim.steps, sim.wall_time
            sim.advance(t)
            walls[i].append(sim.wall_time - w0)
            steps[i].append(sim.steps - s0)
    out = dict(scene=name, skins_dr=list(skins), segments=segments, t_end=t_end)
    for i, skin in enumerate(skins):
        out[f"skin_{skin:g}"] = dict(
            wall_s=float(sum(walls[i])), steps=int(sum(steps[i])),
            step_ms=1e3 * sum(walls[i]) / max(sum(steps[i]), 1),
            reallocations=len(sims[i].reallocations),
            ratio_to_first_median=float(np.median([
                (w / max(n, 1)) / (w0 / max(n0, 1))
                for w, n, w0, n0 in zip(walls[i], steps[i], walls[0], steps[0])])))
    return out


def _meta():
    return dict(machine=platform.platform(), cpus=os.cpu_count(), jax=jax.__version__,
                date=time.strftime("%Y-%m-%d %H:%M"))


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.8))
    labels = [f"{r['scene']}\nskin {r['skin_dr']:g} dr" for r in results]
    ax.bar(labels, [100 * r["share"] for r in results])
    ax.axhline(15, color="k", ls="--", lw=1, label="issue-2 aim: 15 %")
    ax.set_ylabel("neighbour maintenance, % of step time")
    ax.tick_params(axis="x", labelsize=7)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--skins", type=float, nargs="+", default=[0.6])
    ap.add_argument("--only", nargs="+", choices=sorted(SCENES), default=list(SCENES))
    ap.add_argument("--paired", action="store_true",
                    help="time the skins in alternation over the same windows (step cost only)")
    args = ap.parse_args(argv)
    OUT.mkdir(exist_ok=True)
    if args.paired:
        rows = []
        for name in args.only:
            r = paired(name, args.skins)
            print(json.dumps(r), flush=True)
            rows.append(r)
        (OUT / "neighbour_share_paired.json").write_text(
            json.dumps(dict(meta=_meta(), results=rows), indent=2))
        return
    results = []
    for name in args.only:
        for skin in args.skins:
            r = measure(name, skin)
            print(json.dumps(r), flush=True)
            results.append(r)
    (OUT / "neighbour_share.json").write_text(json.dumps(dict(meta=_meta(), results=results),
                                                         indent=2))
    plot(results, OUT / "neighbour_share.png")


if __name__ == "__main__":
    main()
