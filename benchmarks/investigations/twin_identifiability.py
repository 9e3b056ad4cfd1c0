"""How identifiable are β and μ from the levels of the small column collapse of
tests/test_calibrate.py, and how do Adam and Gauss-Newton fare on its twin experiment?

* sensitivity: RMS level change (mm) for μ × 1.1 and β + 0.005, at μ = 1e-3 Pa·s (water) and
  at μ = 0.1 Pa·s (the twin experiment's choice);
* misfit scans along μ (0.1× to 10×) at the true β, and along β at the true μ;
* the twin experiment (truth β = 0.94, μ = 0.1; start β = 0.86, μ ten times off, above and
  below) by the default Adam loop and by Levenberg-Marquardt; and LM at μ_true = 1e-3.

    python -m benchmarks.investigations.twin_identifiability [--adam-steps 60]

Writes benchmarks/results/identifiability.json and identifiability.png.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent.parent / "results"
A = 0.05
DR = A / 7
T_OBS = (0.1 / 3, 0.2 / 3, 0.1)
KW = {"dt_max": 5.5e-4, "level_width": 2.0, "cg_rtol": 1e-10}


def setup():
    import jax.numpy as jnp

    import jisph
    from jisph import _calibrate as C

    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A)
    x = np.arange(0.5 * DR, 4 * A, 2 * DR)
    t = np.repeat(T_OBS, len(x))
    xx = np.tile(x, len(T_OBS))
    ro = C.Rollout(scene, t, xx, checkpoint="none", params=scene.params, **KW)

    def levels(beta, mu):
        return ro.run(scene.params.replace(beta=jnp.asarray(beta), mu=jnp.asarray(mu)))[0]

    return scene, t, xx, levels


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--adam-steps", type=int, default=60)
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    import jax.numpy as jnp

    from jisph import _calibrate as C

    t_start = time.perf_counter()
    scene, t, xx, levels = setup()

    def rms_mm(u, v):
        return float(np.sqrt(np.mean((u - v) ** 2)) * 1e3)

    out = {"meta": {"machine": platform.platform(), "cpus": os.cpu_count(),
                    "date": time.strftime("%Y-%m-%d %H:%M")},
           "scene": {"a": A, "dr": DR, "n_particles": int(scene.state.n), "t_obs": T_OBS,
                     "stations": int(len(xx) // len(T_OBS)), **KW}}
    sens = {}
    for mu in (1e-3, 0.1):
        ref = levels(0.94, mu)
        sens[str(mu)] = {"mu_x1.1_rms_mm": rms_mm(levels(0.94, 1.1 * mu), ref),
                         "beta_plus_0.005_rms_mm": rms_mm(levels(0.945, mu), ref),
                         "level_scale_mm": float(np.max(ref) * 1e3)}
        print("sensitivity", mu, sens[str(mu)], flush=True)
    out["sensitivity"] = sens
    scans = {}
    for mu_true in (1e-3, 0.1):
        ref = levels(0.94, mu_true)
        fac = np.exp(np.linspace(np.log(0.1), np.log(10.0), 13))
        scans[f"mu_at_mu_true_{mu_true}"] = {
            "mu": (fac * mu_true).tolist(),
            "rms_mm": [rms_mm(levels(0.94, f * mu_true), ref) for f in fac]}
        betas = np.linspace(0.86, 0.96, 11)
        scans[f"beta_at_mu_true_{mu_true}"] = {
            "beta": betas.tolist(), "rms_mm": [rms_mm(levels(b, mu_true), ref) for b in betas]}
        print("scans done", mu_true, flush=True)
    out["scans"] = scans

    runs = {}
    for mu_true, mu0, method in ((0.1, 1.0, "adam"), (0.1, 0.01, "adam"),
                                 (0.1, 1.0, "gauss-newton"), (0.1, 0.01, "gauss-newton"),
                                 (1e-3, 1e-2, "gauss-newton")):
        truth = scene.params.replace(beta=jnp.asarray(0.94), mu=jnp.asarray(mu_true))
        y = levels(0.94, mu_true)
        start = truth.replace(beta=jnp.asarray(0.86), mu=jnp.asarray(mu0))
        obj = C.Objective(scene, (t, xx, y), start, ("beta", "mu"), checkpoint="none",
                          rollout_kwargs=KW)
        t0 = time.perf_counter()
        if method == "adam":
            res = obj.calibrate(steps=a.adam_steps, learning_rate=0.1, progress=False)
        else:
            res = obj.calibrate("gauss-newton", steps=12, progress=False)
        key = f"{method}, mu_true {mu_true}, start mu {mu0}"
        b, m = res.values["beta"], res.values["mu"]
        runs[key] = {"beta": b, "mu": m, "beta_error": b - 0.94, "mu_rel_error": m / mu_true - 1,
                     "within_tolerance": bool(abs(b - 0.94) < 0.005
                                              and abs(m / mu_true - 1) < 0.1),
                     "evaluations": res.evaluations, "best_iteration": res.best_iteration,
                     "misfit_before_mm": res.misfit_before * 1e3,
                     "misfit_after_mm": res.misfit_after * 1e3, "wall_s": time.perf_counter() - t0,
                     "history": {"loss": res.loss_history.tolist(),
                                 "beta": res.value_history["beta"].tolist(),
                                 "mu": res.value_history["mu"].tolist()}}
        print(key, {k: v for k, v in runs[key].items() if k != "history"}, flush=True)
    out["runs"] = runs
    out["meta"]["total_s"] = time.perf_counter() - t_start
    dest = pathlib.Path(a.out)
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "identifiability.json").write_text(json.dumps(out, indent=2))
    _plot(out, dest / "identifiability.png")


def _plot(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for mu_true, color in ((1e-3, "tab:blue"), (0.1, "tab:red")):
        s = out["scans"][f"mu_at_mu_true_{mu_true}"]
        axes[0].semilogx(np.asarray(s["mu"]) / mu_true, s["rms_mm"], "o-", color=color,
                         label=f"μ_true = {mu_true} Pa·s")
        s = out["scans"][f"beta_at_mu_true_{mu_true}"]
        axes[1].plot(s["beta"], s["rms_mm"], "o-", color=color, label=f"μ = {mu_true} Pa·s")
    axes[0].set_xlabel("μ / μ_true (β = 0.94)")
    axes[0].set_ylabel("RMS level change (mm)")
    axes[0].legend()
    axes[1].set_xlabel("β (μ = μ_true)")
    axes[1].legend()
    for key, r in out["runs"].items():
        if "mu_true 0.1" in key:
            axes[2].plot(r["history"]["beta"], np.asarray(r["history"]["mu"]), ".-", label=key)
    axes[2].plot([0.94], [0.1], "k*", ms=12)
    axes[2].set_yscale("log")
    axes[2].set_xlabel("β")
    axes[2].set_ylabel("μ (Pa·s)")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
