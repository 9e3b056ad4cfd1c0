"""What a scene saves by not tracing what it does not need (issue 5).

    python -m benchmarks.specialisation

Each comparison times the same scene's scanned steps (after compilation, best of 3 windows of
the same simulated time) with one static choice flipped:

- viscosity: `SceneConfig(viscosity=False)` leaves the pairs and the viscous sum of eq. (9)
  out of the trace (the density (12) and the viscous term (13) of stage 1);
- open end: an outfall (removal, parking lattice) against a closed end;
- inactive particles: the hump case with most of its fluid already parked (removed through
  the outfall) against all of it active: parked particles have no pairs, but they still hold
  their slots in the fixed-size arrays.

- solid rows: walls and dummies never move, so the terms only fluid needs (the viscous pairs
  of eq. 9 on the wide jax-md table, the pressure gradient (6), the wall guard) run on the
  fluid rows alone (`NeighborSpec.fluid_rows`, set by every scene builder) against all rows
  (`fluid_rows=None`), for the hump (38 % solid) and Martin & Moyce (a/dr = 10, 75 % solid).

Not implemented, so not measured: the PPE's solid-solid pairs kept from step to step (the
density, the PPE assembly and the mat-vec still run on every row: a wall row of A = Eᵀ L E
sums its dummies' rows, so those rows are needed, and their pairs are rebuilt each step).
Writes benchmarks/results/specialisation.json.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import platform
import time

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent / "results"


def time_per_step(scene, window=0.05, repeats=3):
    sim = scene.simulation(chunk_steps=64)
    sim.advance(window)  # compile and warm up
    best = None
    for k in range(repeats):
        s0, w0 = sim.steps, sim.wall_time
        sim.advance(window * (k + 2))
        per = (sim.wall_time - w0) / max(1, sim.steps - s0)
        best = per if best is None else min(best, per)
    return dict(s_per_step=best, steps=sim.steps, n=int(scene.state.n),
                n_active_fluid=int(np.sum(np.asarray(sim.state.active)
                                          & (np.asarray(sim.state.kind) == 0))))


def main():
    import jax.numpy as jnp

    import jisph

    res = {"meta": dict(machine=platform.platform(), cpus=os.cpu_count(),
                        date=time.strftime("%Y-%m-%d %H:%M"))}
    case = jisph.load_case("ozmen_cagatay_2014", dr=0.025)
    base = case.build()
    pairs = {}
    pairs["viscosity"] = (base, dataclasses.replace(
        base, config=dataclasses.replace(base.config, viscosity=False)))
    closed = jisph.load_case("ozmen_cagatay_2014", dr=0.025, **{"geometry.closed_end": True})
    pairs["open end"] = (base, closed.build())
    # most of the reservoir parked, as if it had left through the outfall
    st = base.state
    kind = np.asarray(st.kind)
    fl = np.flatnonzero(kind == 0)
    x = np.asarray(st.position).copy()
    active = np.asarray(st.active).copy()
    x0, y0, spacing, columns = base.config.park
    gone = fl[: int(0.75 * len(fl))]
    i = gone
    x[gone] = np.stack([x0 + (i % columns) * spacing, y0 - (i // columns) * spacing], 1)
    active[gone] = False
    parked = dataclasses.replace(base, state=st.replace(
        position=jnp.asarray(x, st.position.dtype), active=jnp.asarray(active)))
    pairs["inactive particles (75 % of the fluid parked)"] = (base, parked)
    for label, sc in (("hump", base),
                      ("Martin & Moyce", jisph.load_case("martin_moyce_1952").build())):
        every = dataclasses.replace(sc, spec=dataclasses.replace(sc.spec, fluid_rows=None))
        pairs[f"solid rows skip the fluid-only terms ({label})"] = (every, sc)
    for name, (with_, without) in pairs.items():
        a, b = time_per_step(with_), time_per_step(without)
        res[name] = dict(with_term=a, without_term=b,
                         saving=1.0 - b["s_per_step"] / a["s_per_step"])
        print(f"{name}: {a['s_per_step'] * 1e3:.2f} ms -> {b['s_per_step'] * 1e3:.2f} ms per step "
              f"({100 * res[name]['saving']:.0f} % saved)", flush=True)
    res["meta"]["load_average_at_end"] = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    (OUT / "specialisation.json").write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
