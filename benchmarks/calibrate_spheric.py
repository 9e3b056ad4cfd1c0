"""Calibrate β and μ against the measured SPHERIC Test 5 profiles (Janosi et al. 2004, wet bed,
d = 38 mm) and check the snapshots that were not fitted (issue 4).

Fits the smooth level (`jisph._calibrate`) to the digitised profiles of some snapshots
(default k = 1-4, t = 0.156-0.343 s) by Levenberg-Marquardt on forward-mode Jacobians, then
runs the start and the calibrated parameters to t = 0.593 s and compares the RMS level misfit
per snapshot, fitted and held out (k = 5-8). Overturned parts of the digitised profiles are
dropped (the smooth level is a depth, not an upper surface).

    python -m benchmarks.calibrate_spheric [--dr 0.0095] [--dt-max 4.8e-4] [--evaluations 10]
    python -m benchmarks.calibrate_spheric --scan     # forward misfit on a coarse (β, μ) grid

Writes benchmarks/results/calibrate_spheric.json and calibrate_spheric.png. On the shared
2-core CPU machine the default run takes about half an hour.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np

OUT = pathlib.Path(__file__).resolve().parent / "results"


def per_snapshot(k, level, data_level):
    out = {}
    for kk in np.unique(k):
        m = k == kk
        out[int(kk)] = float(np.sqrt(np.mean((level[m] - data_level[m]) ** 2)))
    return out


def run(dr=0.0095, dt_max=4.8e-4, evaluations=10, fit=(1, 2, 3, 4), beta0=0.94, mu0=1e-3,
        level_width=2.0, out=OUT, plot=True):
    import jax.numpy as jnp

    import jisph  # noqa: F401  (float64)
    from jisph import _calibrate as C

    scene = jisph.load_case("spheric_test5", **{"resolution.dr": dr}).build()
    data = C.spheric_test5_data()
    fit = tuple(int(v) for v in fit)
    sel = np.isin(data["k"], fit)
    fit_data = {key: v[sel] for key, v in data.items()}
    params0 = scene.params.replace(beta=jnp.asarray(beta0), mu=jnp.asarray(mu0))
    kw = dict(dt_max=dt_max, level_width=level_width)
    t0 = time.perf_counter()
    obj = C.Objective(scene, fit_data, params0, ("beta", "mu"), checkpoint="none",
                      rollout_kwargs=kw)
    res = obj.calibrate("gauss-newton", steps=evaluations)
    t_fit = time.perf_counter() - t0
    full = C.Rollout(scene, data["t"], data["x"], checkpoint="none", params=params0, **kw)
    lv0, info0 = full.run(params0)
    lv1, info1 = full.run(res.params)
    before = per_snapshot(data["k"], lv0, data["level"])
    after = per_snapshot(data["k"], lv1, data["level"])
    held = ~sel

    def rms(lv, m):
        return float(np.sqrt(np.mean((lv[m] - data["level"][m]) ** 2)))

    summary = {
        "meta": {"machine": platform.platform(), "cpus": os.cpu_count(),
                 "load_average_at_end": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M")},
        "scene": {"dr": dr, "n_particles": int(scene.state.n),
                  "n_fluid": int(np.sum(np.asarray(scene.state.kind) == 0)),
                  "case": "spheric_test5 (cases/spheric_test5.toml at this dr)"},
        "settings": {"dt_max": dt_max, "fit_steps": obj.rollout.n_steps,
                     "full_steps": full.n_steps, "level_width_dr": level_width,
                     "optimizer": "gauss-newton (Levenberg-Marquardt, forward-mode Jacobian)",
                     "evaluations": res.evaluations, "fit_snapshots": list(fit),
                     "held_out_snapshots": sorted(int(v) for v in set(data["k"]) - set(fit)),
                     "points_fit": int(sel.sum()), "points_held_out": int(held.sum())},
        "start": {"beta": beta0, "mu": mu0},
        "calibrated": res.values,
        "gradients_at_calibrated": res.gradients,
        "misfit_fit_m": {"before": res.misfit_before, "after": res.misfit_after},
        "misfit_held_out_m": {"before": rms(lv0, held), "after": rms(lv1, held)},
        "misfit_all_m": {"before": rms(lv0, np.ones_like(held)),
                         "after": rms(lv1, np.ones_like(held))},
        "misfit_per_snapshot_m": {"before": before, "after": after},
        "history": {"loss": res.loss_history.tolist(),
                    "beta": res.value_history["beta"].tolist(),
                    "mu": res.value_history["mu"].tolist()},
        "max_dt_over_cfl_rule": [float(np.max(np.asarray(i.dt) / np.asarray(i.dt_rule)))
                                 for i in (info0, info1)],
        "wall_s": {"calibration": t_fit, "total": time.perf_counter() - t0},
    }
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibrate_spheric.json").write_text(json.dumps(summary, indent=2))
    if plot:
        _plot(out / "calibrate_spheric.png", data, lv0, lv1, fit, summary)
    return summary


def _plot(path, data, lv0, lv1, fit, summary):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jisph._calibrate import SPHERIC5_FILE
    from jisph._data import read_csv

    raw = read_csv(SPHERIC5_FILE, required=("k", "t_s", "x_cm", "y_cm"))
    fig, axes = plt.subplots(4, 2, figsize=(12, 11), sharex=True, sharey=True)
    for ax, k in zip(axes.flat, range(1, 9)):
        m = data["k"] == k
        r = raw["k"] == k
        ax.plot(raw["x_cm"][r] / 100, raw["y_cm"][r] / 100, "k-", lw=0.8,
                label="measured (digitised)")
        ax.plot(data["x"][m], data["level"][m], "k.", ms=3, label="points used")
        ax.plot(data["x"][m], lv0[m], "-", color="tab:blue", lw=1.2,
                label=f"start β={summary['start']['beta']:.3g}, μ={summary['start']['mu']:.2g}")
        cal = summary["calibrated"]
        ax.plot(data["x"][m], lv1[m], "-", color="tab:red", lw=1.2,
                label=f"calibrated β={cal['beta']:.3f}, μ={cal['mu']:.3g}")
        tag = "fitted" if k in fit else "held out"
        b = summary["misfit_per_snapshot_m"]["before"][k] * 1e3
        a = summary["misfit_per_snapshot_m"]["after"][k] * 1e3
        ax.set_title(f"t = {data['t'][m][0]:.3f} s ({tag}): RMS {b:.1f} → {a:.1f} mm",
                     fontsize=9)
        ax.set_ylim(0, 0.16)
    axes.flat[0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("x from the back wall (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("level (m)")
    fig.suptitle("SPHERIC Test 5 (Janosi et al. 2004, d = 38 mm): smooth level before and after "
                 "calibrating β and μ", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def scan(betas=(0.9, 0.94, 0.98), mus=(1e-3, 1e-2, 1e-1), dr=0.0095, dt_max=4.8e-4,
         fit=(1, 2, 3, 4), level_width=2.0, out=OUT):
    """Forward-only misfit on a coarse (β, μ) grid: is there a better basin than the one the
    local fit found?"""
    import jax.numpy as jnp

    import jisph
    from jisph import _calibrate as C

    scene = jisph.load_case("spheric_test5", **{"resolution.dr": dr}).build()
    data = C.spheric_test5_data()
    sel = np.isin(data["k"], fit)
    full = C.Rollout(scene, data["t"], data["x"], checkpoint="none", dt_max=dt_max,
                     level_width=level_width)
    rows = []
    for b in betas:
        for m in mus:
            p = scene.params.replace(beta=jnp.asarray(b), mu=jnp.asarray(m))
            lv, _ = full.run(p)
            r = (lv - data["level"]) ** 2
            rows.append({"beta": b, "mu": m, "fit_rms_m": float(np.sqrt(np.mean(r[sel]))),
                         "held_out_rms_m": float(np.sqrt(np.mean(r[~sel])))})
            print(json.dumps(rows[-1]), flush=True)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibrate_spheric_scan.json").write_text(json.dumps(rows, indent=2))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dr", type=float, default=0.0095)
    ap.add_argument("--dt-max", type=float, default=4.8e-4)
    ap.add_argument("--evaluations", type=int, default=10)
    ap.add_argument("--fit", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--scan", action="store_true",
                    help="only the forward misfit on a coarse (beta, mu) grid")
    a = ap.parse_args(argv)
    if a.scan:
        scan(dr=a.dr, dt_max=a.dt_max, fit=a.fit, out=a.out)
        return
    s = run(a.dr, a.dt_max, a.evaluations, a.fit, out=a.out)
    print(json.dumps({k: s[k] for k in ("calibrated", "misfit_fit_m", "misfit_held_out_m",
                                         "misfit_per_snapshot_m")}, indent=2))


if __name__ == "__main__":
    main()
