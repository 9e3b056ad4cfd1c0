"""Why still water does not stay still: the unstable modes of one linearised step.

    python -m benchmarks.investigations.still_water_modes [--quick]

A small still tank (0.3 m x 0.2 m of water, dr = 0.02 m, 150 fluid particles) is linearised
about its initial state: J = d(step)/d(x, u) on the fluid particles, by `jax.jacfwd` through the
whole step (the CG differentiates as a linear solve, here to a relative residual of 1e-12),
with the neighbour list held fixed. An eigenvalue λ of J with |λ| > 1 is a mode that grows by
|λ| per step, at the rate ln|λ| / Δt per second. A scheme that kept still water still would
have none above 1 beyond round-off: the continuum has only neutral surface waves.

For each scheme option the JSON records the leading rates, whether they are real (monotone
growth) and where the leading mode lives (its share on the top row and the one below). One
check ties the linearisation to the real step: the state perturbed by 1e-4 dr along the leading
mode and the unperturbed one are both stepped for 0.1 s; the measured growth of their difference
is compared with λ^steps. Results: ``benchmarks/results/still_water_modes.{json,png}``.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import platform
import time

import numpy as np

from benchmarks._common import cpu_model

OUT = pathlib.Path(__file__).resolve().parent.parent / "results"
TANK = {"length": 0.3, "depth": 0.2, "dr": 0.02}  # m

# (name, still_tank config keywords, Params overrides)
OPTIONS = [
    ("projection, rule (11)", {"free_surface": "smooth", "projection_stabilisation": 0.0}, {}),
    ("brookshaw (the flood cases' default)", {"laplacian": "brookshaw"}, {}),
    ("brookshaw, dt / 2.9", {"laplacian": "brookshaw", "dt_max": 5e-4}, {}),
    ("brookshaw, hard surface rule", {"laplacian": "brookshaw", "free_surface": "hard"}, {}),
    ("brookshaw, mixed source", {"laplacian": "brookshaw", "source": "mixed"}, {}),
    ("brookshaw, mixed source, alpha 0.3", {"laplacian": "brookshaw", "source": "mixed"},
     {"source_relaxation": 0.3}),
    ("brookshaw, compression source", {"laplacian": "brookshaw", "source": "compression"}, {}),
    ("brookshaw, shifting", {"laplacian": "brookshaw", "shifting": True}, {}),
    ("brookshaw, h/dr 2.0", {"laplacian": "brookshaw"}, {"h_over_dr": 2.0}),
    # the still tank's scheme (`jisph.still_tank`): no detection, P = 0 carried by the kernel's
    # truncated support, D G stabilised by eps (L of eq. 8)
    ("projection, kernel surface, eps 1e-3 (the still tank's default)", {}, {}),
    ("projection, kernel surface, eps 0", {"projection_stabilisation": 0.0}, {}),
    ("projection, kernel surface, eps 1e-4", {"projection_stabilisation": 1e-4}, {}),
    ("projection, kernel surface, eps 1e-2", {"projection_stabilisation": 1e-2}, {}),
]
QUICK = [o for o in OPTIONS if o[0].startswith(
    ("projection, rule", "brookshaw (", "projection, kernel surface, eps 1e-3"))]


def linearise(config_kw: dict, param_kw: dict, length=TANK["length"], depth=TANK["depth"],
              dr=TANK["dr"]):
    """J of one step about the tank's initial state, the step function and the base point."""
    import jax
    import jax.numpy as jnp

    import jisph
    from jisph._step import make_step

    # a tight CG, so that the check below measures the dynamics, not the solver's tolerance
    config_kw = {"cg_rtol": 1e-12, **config_kw}
    params = jisph.Params.create(u_ref=math.sqrt(9.81 * depth), **param_kw)
    scene = jisph.still_tank(length, depth, dr=dr, params=params, **config_kw)
    from jisph import Simulation
    sim = Simulation.from_scene(scene, chunk_steps=16)
    st0 = sim.state
    if sim.config.dt_max is not None:
        st0 = st0.replace(dt=jnp.minimum(st0.dt, sim.config.dt_max))
    step = make_step(sim.config, sim.spec, sim.pair_capacity, solids=sim.solids)
    fl = np.where((np.asarray(st0.kind) == jisph.Kind.FLUID) & np.asarray(st0.active))[0]
    nf = len(fl)

    def advance(z):
        """One step of the fluid's (x, u), every other particle and the list held."""
        st = st0.replace(position=st0.position.at[fl].set(z[:2 * nf].reshape(nf, 2)),
                         velocity=st0.velocity.at[fl].set(z[2 * nf:].reshape(nf, 2)))
        (st1, _, _), _ = step((st, sim.nbrs, jnp.zeros((), jnp.int32)), sim.params,
                              st0.time + 1e3)
        return jnp.concatenate([st1.position[fl].ravel(), st1.velocity[fl].ravel()])

    z0 = jnp.concatenate([st0.position[fl].ravel(), st0.velocity[fl].ravel()])
    t0 = time.perf_counter()
    jac = np.asarray(jax.jit(jax.jacfwd(advance))(z0))
    return dict(jac=jac, advance=jax.jit(advance), z0=z0, dt=float(st0.dt),
                x=np.asarray(st0.position)[fl], jac_s=time.perf_counter() - t0)


def analyse(name, config_kw, param_kw, dr=TANK["dr"], check_steps=70):
    import jax.numpy as jnp

    lin = linearise(config_kw, param_kw, dr=dr)
    jac, dt, x = lin["jac"], lin["dt"], lin["x"]
    n = len(x)
    ev, vecs = np.linalg.eig(jac)
    order = np.argsort(-np.abs(ev))
    ev, vecs = ev[order], vecs[:, order]
    rates = np.log(np.abs(ev)) / dt
    lead = np.real(vecs[:, 0])
    amp = (np.abs(lead[:2 * n]).reshape(n, 2).sum(1) / max(np.abs(lead[:2 * n]).max(), 1e-300)
           + np.abs(lead[2 * n:]).reshape(n, 2).sum(1) / max(np.abs(lead[2 * n:]).max(), 1e-300))
    row = np.round((x[:, 1].max() - x[:, 1]) / dr).astype(int)  # 0 = top row
    # the real step, perturbed along the leading mode (positions by 1e-4 dr at most: small enough
    # to stay linear, large against what the CG leaves at its tolerance)
    eps = 1e-4 * dr / max(np.abs(lead[:2 * n]).max(), 1e-300)
    za, zb = lin["z0"] + eps * jnp.asarray(lead), lin["z0"]
    for _ in range(check_steps):
        za, zb = lin["advance"](za), lin["advance"](zb)
    measured = float(np.linalg.norm(np.asarray(za - zb)) / (eps * np.linalg.norm(lead)))
    return {
        "option": name, "config": config_kw, "params": param_kw, "fluid_particles": n,
        "dt_s": dt, "jacobian_s": round(lin["jac_s"], 2),
        "leading_rates_per_s": [round(float(r), 3) for r in rates[:8]],
        "leading_real": bool(abs(ev[0].imag) < 1e-12),
        "modes_above_1": int(np.sum(np.abs(ev) > 1 + 1e-9)),
        "lead_share_top_row": round(float(amp[row == 0].sum() / amp.sum()), 3),
        "lead_share_second_row": round(float(amp[row == 1].sum() / amp.sum()), 3),
        "check": {"steps": check_steps, "t_s": check_steps * dt,
                  "predicted_growth": float(np.abs(ev[0]) ** check_steps),
                  "measured_growth": measured},
        "_mode": lead, "_x": x,
    }


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in rows if r["option"] in {o[0] for o in QUICK}]
    fig, axes = plt.subplots(1, len(shown), figsize=(6 * len(shown), 3.6), squeeze=False)
    for ax, r in zip(axes[0], shown):
        x, v = r["_x"], r["_mode"]
        n = len(x)
        u = v[2 * n:].reshape(n, 2)
        ax.scatter(x[:, 0], x[:, 1], s=6, c="0.7")
        ax.quiver(x[:, 0], x[:, 1], u[:, 0], u[:, 1], color="C3", scale=8)
        ax.set_aspect("equal")
        ax.set_title(f"{r['option']}\nleading mode (velocity), "
                     f"{r['leading_rates_per_s'][0]:.1f} /s", fontsize=9)
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the two operators only")
    args = ap.parse_args(argv)
    rows = []
    for name, cfg, prm in (QUICK if args.quick else OPTIONS):
        r = analyse(name, cfg, prm)
        print(f"{name:40s} rates {r['leading_rates_per_s'][:3]} /s, "
              f"top/second row {r['lead_share_top_row']}/{r['lead_share_second_row']}, "
              f"growth over {r['check']['t_s']:.3f} s: predicted "
              f"{r['check']['predicted_growth']:.3f}, measured {r['check']['measured_growth']:.3f}",
              flush=True)
        rows.append(r)
    OUT.mkdir(exist_ok=True)
    stem = "still_water_modes_quick" if args.quick else "still_water_modes"
    plot(rows, OUT / f"{stem}.png")
    out = {"machine": f"{platform.node()}: {cpu_model()}",
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "tank": {f"{k}_m": v for k, v in TANK.items()},
           "rows": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]}
    (OUT / f"{stem}.json").write_text(json.dumps(out, indent=1))
    print("wrote", OUT / f"{stem}.json")


if __name__ == "__main__":
    main()
