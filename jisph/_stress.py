"""Stress runs of the scheme: the still tank (optionally jittered) and the Martin & Moyce
column pushed in CFL or run in float32, each with the diagnostics a failure is judged by (NaN
or Inf, fluid across a wall, the mass as the fluid count, kinetic energy, CG iterations, and
whether a stopped run kept a finite last good state). `benchmarks/stress.py` runs the suite;
`tests/test_stress.py` its short set.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax.numpy as jnp
import numpy as np

from . import _scenes as scenes
from ._results import SimulationError
from ._simulate import Simulation
from ._state import Params

__all__ = ["collapse", "diagnose", "dtype_compare", "jittered", "still_tank"]


def jittered(scene, amplitude: float, seed: int = 0):
    """`scene` with its fluid positions moved by up to `amplitude`·dr in x and y (uniform)."""
    rng = np.random.default_rng(seed)
    x = np.asarray(scene.state.position).copy()
    fl = np.asarray(scene.state.kind) == 0
    x[fl] += rng.uniform(-amplitude, amplitude, size=(int(fl.sum()), 2)) * scene.config.dr
    state = scene.state.replace(position=jnp.asarray(x, scene.state.position.dtype))
    return dataclasses.replace(scene, state=state)


def diagnose(scene, sim, box):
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
    depth, length = 0.5, 1.0
    scene = scenes.still_tank(length=length, depth=depth, dr=dr, **config)
    if jitter:
        scene = jittered(scene, jitter, seed)
    sim = Simulation.from_scene(scene, chunk_steps=128)
    m_total = float(scene.params.rho0) * dr * dr * int(np.sum(np.asarray(scene.state.kind) == 0))
    scale = m_total * 9.81 * depth  # M g H
    box = (-0.5 * dr, length + 0.5 * dr, -0.5 * dr)  # the wall particle lines
    t_s, ke, vmax = [0.0], [diagnose(scene, sim, box)["kinetic_energy"] / scale], []
    stop = None
    t0 = time.perf_counter()
    try:
        for t in np.arange(every, t_end + 1e-9, every):
            sim.advance(float(t))
            d = diagnose(scene, sim, box)
            t_s.append(float(t))
            ke.append(d["kinetic_energy"] / scale)
            vmax.append(d["v_max"])
    except SimulationError as e:
        stop = str(e)
    out = diagnose(scene, sim, box)
    out.update(t_end=t_end, jitter_dr=jitter, config=config, wall_s=time.perf_counter() - t0,
               stopped=stop, time=t_s, ke_over_MgH=ke, v_max_series=vmax,
               ke_max_over_MgH=float(np.max(ke)), v_max_over_sqrt_gH=float(
                   np.max(vmax) / math.sqrt(9.81 * depth)) if vmax else 0.0,
               last_good_state_finite=out["finite"])
    return out


def collapse(t_end=0.3, a_over_dr=10, cfl=0.1, dtype="float64", **config):
    """The Martin & Moyce column (a = 0.05715 m) to `t_end`: the front and the diagnostics."""
    a = 0.05715
    dr = a / a_over_dr
    tank = 15 * a
    params = Params.create(cfl=cfl, u_ref=math.sqrt(9.81 * 2 * a),
                                 dtype=jnp.float64 if dtype == "float64" else jnp.float32)
    scene = scenes.column_collapse(a=a, dr=dr, tank_length=tank, params=params, dtype=dtype,
                                  **config)
    sim = Simulation.from_scene(scene, chunk_steps=128)
    stop = None
    t0 = time.perf_counter()
    try:
        sim.advance(t_end)
    except SimulationError as e:
        stop = str(e)
    out = diagnose(scene, sim, (-0.5 * dr, tank + 0.5 * dr, -0.5 * dr))  # the wall lines
    out.update(cfl=cfl, dtype=dtype, a_over_dr=a_over_dr, config=config,
               wall_s=time.perf_counter() - t0, stopped=stop,
               front_over_a=scenes.front_position(sim.state, dr) / a, rejected=sim.rejected,
               last_good_state_finite=out["finite"])
    return out


def dtype_compare(t_end=0.3):
    r64 = collapse(t_end=t_end, dtype="float64")
    r32 = collapse(t_end=t_end, dtype="float32")
    return dict(float64=r64, float32=r32,
                front_difference_over_a=abs(r64["front_over_a"] - r32["front_over_a"]),
                wall_ratio_32_over_64=r32["wall_s"] / r64["wall_s"])
