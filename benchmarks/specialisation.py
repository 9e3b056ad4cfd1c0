"""What a scene saves by not tracing what it does not need (issue 5).

    python -m benchmarks.specialisation

Each comparison times the same scene's scanned steps with one static choice flipped: the same
compiled chunk (0.1 s of simulated time from the state at t = 0.05 s) rerun 9 times per
variant, alternating between the two, median seconds per step:

- viscosity: `SceneConfig(viscosity=False)` leaves the pairs and the viscous sum of eq. (9)
  out of the trace (the density (12) and the viscous term (13) of stage 1);
- open end: an outfall (removal, parking lattice) against a closed end;
- inactive particles: the hump case with most of its fluid already parked (removed through
  the outfall) against all of it active: parked particles have no pairs, but they still hold
  their slots in the fixed-size arrays.

- solid rows: walls and dummies never move, so the terms only fluid needs (the viscous pairs
  of eq. 9 on the wide jax-md table, the pressure gradient (6), the wall guard) run on the
  fluid rows alone (`NeighborSpec.fluid_rows`, set by every scene builder) against all rows
  (`fluid_rows=None`), for the hump (38 % solid) and Martin & Moyce (a/dr = 10, 75 % solid),
  both without the static solid pairs (which need the fluid rows);
- static solid pairs: the pairs between two solids found once and folded onto the wall
  particles of the PPE (`_neighbors.SolidPairs`, `SceneConfig.static_solid_pairs`), so each
  step prunes and evaluates only the fluid rows and the solid rows' fluid neighbours, against
  every pair every step; for the hump, Martin & Moyce and SPHERIC Test 5 (20 % solid).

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


def chunk_timer(scene, warm=0.05, window=0.1):
    """A closure that reruns the same scanned chunk (the steps from t = `warm` over `window`
    of simulated time, from the same state) and returns its seconds per step."""
    import jax

    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=64)
    sim.advance(warm)  # compile, allocate, and reach a moving flow
    chunk = sim._chunk()
    args = (sim.state, sim.nbrs, sim.params,
            jax.numpy.asarray(warm + window, sim.state.time.dtype))
    out = jax.block_until_ready(chunk(*args))
    steps = int(np.sum(np.asarray(out[3].taken)))
    info = dict(steps=steps, n=int(scene.state.n),
                n_active_fluid=int(np.sum(np.asarray(sim.state.active)
                                          & (np.asarray(sim.state.kind) == 0))))

    def run():
        t0 = time.perf_counter()
        jax.block_until_ready(chunk(*args))
        return (time.perf_counter() - t0) / steps

    return run, info


def paired(with_, without, repeats=9):
    """Median seconds per step of each variant, timed alternately (A B A B ...) so that the
    machine's drift falls on both."""
    (ra, ia), (rb, ib) = chunk_timer(with_), chunk_timer(without)
    ta, tb = [], []
    for _ in range(repeats):
        ta.append(ra())
        tb.append(rb())
    return (dict(ia, s_per_step=float(np.median(ta)), all=ta),
            dict(ib, s_per_step=float(np.median(tb)), all=tb))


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
    # the closed channel has 3057 particles, past the two-level threshold of "auto" (3000):
    # Jacobi in both, so that only the open end differs
    closed = jisph.load_case("ozmen_cagatay_2014", dr=0.025, **{"geometry.closed_end": True,
                                                                 "solver.preconditioner": "jacobi"})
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
    mm = jisph.load_case("martin_moyce_1952").build()
    for label, sc in (("hump", base), ("Martin & Moyce", mm)):
        sc = dataclasses.replace(sc, config=dataclasses.replace(sc.config,
                                                                static_solid_pairs=False))
        every = dataclasses.replace(sc, spec=dataclasses.replace(sc.spec, fluid_rows=None))
        pairs[f"solid rows skip the fluid-only terms ({label})"] = (every, sc)
    for label, sc in (("hump", base), ("Martin & Moyce", mm),
                      ("SPHERIC Test 5", jisph.load_case("spheric_test5").build())):
        every = dataclasses.replace(sc, config=dataclasses.replace(sc.config,
                                                                   static_solid_pairs=False))
        pairs[f"solid-solid pairs found once ({label})"] = (every, sc)
    for name, (with_, without) in pairs.items():
        a, b = paired(with_, without)
        res[name] = dict(with_term=a, without_term=b,
                         saving=1.0 - b["s_per_step"] / a["s_per_step"])
        print(f"{name}: {a['s_per_step'] * 1e3:.2f} ms -> {b['s_per_step'] * 1e3:.2f} ms per step "
              f"({100 * res[name]['saving']:.0f} % saved)", flush=True)
    res["meta"]["load_average_at_end"] = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    (OUT / "specialisation.json").write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
