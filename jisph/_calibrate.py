"""Gradient calibration of the free-surface threshold β and the viscosity μ against measured
free-surface profiles (issue 4).

Three layers, each usable on its own:

1. `smooth_level` (`_rollout`): a differentiable water level (the equivalent depth).

2. `Rollout` / `rollout` (`_rollout`): a differentiable forward run on a fixed step schedule,
   with checkpointing policies.

3. `calibrate` / `Objective` — the loss is the mean squared level misfit at the measured
   points,

       L(β, μ) = (1/Σw) Σ_p w_p (level(x_p, t_p; β, μ) − y_p)²      (m²; w_p = 1 by default),

   and the reported misfit is its root, the RMS level error in m. It is minimised over
   unconstrained variables θ: a parameter with bounds (lo, hi) is lo + (hi − lo)·sigmoid(θ) (β:
   (0.5, 0.99), the flood scheme's 0.7 and the paper's range 0.8-0.99), one with (lo, ∞) is lo +
   exp(θ) (μ: (0, ∞), so μ = exp(θ) > 0). Optimisers: an optax loop (default `optax.adam`,
   reverse-mode gradient through the checkpointed rollout), or ``optimizer="gauss-newton"``:
   Levenberg-Marquardt on the residuals with a forward-mode Jacobian (one tangent per parameter;
   memory does not grow with the number of steps). With two parameters the latter needs far fewer
   rollouts (measured on the twin experiment of the tests: 8 evaluations to round-off, where Adam at
   lr = 0.1 is not within the tolerance after 40; benchmarks/results/identifiability.json).

4. `identifiability` (what the data fix: eigen-directions of JᵀJ, standard errors,
   correlations; `Objective.identifiability` at the start and the calibrated values) and the
   held-out split (`holdout_mask` of --holdout SPECs, `misfit_summary`), docs/decisions.md D8.

Limits (measured). The gradients are exact for the discrete model (central differences agree
to 1e-7 on the 183-step collapse of the tests), but the loss can be rough on small scales:
on a finer collapse (a/dr = 10, 321 steps) at β = 0.95 the gradient −2.04e-5 is confirmed by
a central difference with h = 1e-7, while h = 1e-4 gives −2.6e-6 and h = 1e-3 +3.6e-7 (at
β = 0.90 all agree). The local derivative of a long nonlinear rollout need not be the slope
of its landscape; roughness grows with the resolution and the length of the run. Prefer
starts on the smooth side, step control (Gauss-Newton rejects steps that do not lower the
loss), wider ε or level kernels, or shorter fitting windows. Against SPHERIC Test 5
(benchmarks/calibrate_spheric.py) the RMS misfit of about 18 mm moves by less than 2 %
over β ∈ [0.9, 0.98], μ ∈ [1e-3, 0.1]: it comes from what β and μ cannot change (the bore
arrives early: instant gate removal, a 4-particle tailwater at dr = 9.5 mm).

With the hard free-surface rule (11), `SceneConfig(free_surface="hard")`, the particles'
classification is a step function of β: d(loss)/dβ is zero almost everywhere (and undefined
where a particle sits exactly at β ρ0), so a gradient carries no information about β.
Calibration therefore uses the smooth rule (the default, a C¹ ramp of width ε =
Params.surface_width around β ρ0), and `calibrate` refuses to calibrate β on a hard-rule scene.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time as _time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._state import Params
from ._validate import overturned  # noqa: F401  (public here too)
from ._cases import load_case
from ._layout import SceneBatch, stack_scenes
from ._rollout import (CFLWarning, LevelGauge, Rollout, RolloutError, RolloutInfo,  # noqa: F401
                       BatchRollout, gauge_for, rollout, schedule, smooth_level)
from ._scenes import bed_elevation, bed_polyline
from ._data import read_csv
from ._validate import data_points, pressure_points, relative_error

SECANTS = ("forward", "central")  # Gauss-Newton's secant Jacobians (D16)
DEFAULT_BOUNDS = {"beta": (0.5, 0.99), "mu": (0.0, math.inf), "gate_speed": (0.0, math.inf),
                  "friction_coefficient": (0.0, math.inf)}


# -- 3. calibration ----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Transform:
    lo: float
    hi: float

    def forward(self, theta):  # θ -> value
        if math.isfinite(self.lo) and math.isfinite(self.hi):
            return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(theta)
        if math.isfinite(self.lo):
            return self.lo + jnp.exp(theta)
        if math.isfinite(self.hi):
            return self.hi - jnp.exp(theta)
        return theta

    def inverse(self, value):  # value -> θ
        v = float(value)
        if math.isfinite(self.lo) and math.isfinite(self.hi):
            u = (v - self.lo) / (self.hi - self.lo)
            if not 0.0 < u < 1.0:
                raise ValueError(f"start value {v} outside the bounds ({self.lo}, {self.hi})")
            return math.log(u / (1.0 - u))
        if math.isfinite(self.lo):
            if not v > self.lo:
                raise ValueError(f"start value {v} not above the bound {self.lo}")
            return math.log(v - self.lo)
        if math.isfinite(self.hi):
            if not v < self.hi:
                raise ValueError(f"start value {v} not below the bound {self.hi}")
            return math.log(self.hi - v)
        return v


@dataclasses.dataclass
class CalibrationResult:
    """Outcome of `calibrate`.

    Attributes:
      values: calibrated parameter values (the evaluated iterate with the lowest loss).
      params: `Params` with those values.
      loss_history: loss at each evaluated iterate (m²), iterate 0 = the start.
      value_history: ``{name: [values at each iterate]}``.
      grad_history: ``{name: [d loss / d value at each iterate]}`` (natural units).
      gradients: d loss / d value at the returned values.
      misfit_before, misfit_after: RMS level misfit (m) at the start and the returned values.
      loss_before, loss_after: the corresponding losses (m²).
      best_iteration: index of the returned iterate.
      n_steps: time steps per rollout; wall_time: seconds for the whole loop.
      levels_before, levels_after: simulated levels at the data points (m).
      evaluations: rollouts (with gradient or Jacobian) the loop ran.
      jacobian_before, jacobian_after: Gauss-Newton only (None with optax): the Jacobian in
        θ ``{name: [M]}`` of the weighted residuals at the start and the returned values,
        and residuals_before, residuals_after those residuals [M] (loss = Σ r²); what
        `Objective.identifiability` reads instead of evaluating them again.
    """

    values: dict
    params: Params
    loss_history: np.ndarray
    value_history: dict
    grad_history: dict
    gradients: dict
    misfit_before: float
    misfit_after: float
    loss_before: float
    loss_after: float
    best_iteration: int
    n_steps: int
    wall_time: float
    levels_before: np.ndarray
    levels_after: np.ndarray
    evaluations: int = 0
    jacobian_before: Optional[dict] = None
    jacobian_after: Optional[dict] = None
    residuals_before: Optional[np.ndarray] = None
    residuals_after: Optional[np.ndarray] = None


def as_points(data):
    """``(t[M], x[M], level[M])`` from a dict with keys t, x, level, a 3-tuple, or an [M, 3]
    array."""
    if isinstance(data, dict):
        t, x, y = data["t"], data["x"], data["level"]
    elif isinstance(data, np.ndarray) and data.ndim == 2:
        t, x, y = data[:, 0], data[:, 1], data[:, 2]
    else:
        t, x, y = data
    t, x, y = (np.asarray(v, float).ravel() for v in (t, x, y))
    if not (t.shape == x.shape == y.shape) or t.size == 0:
        raise ValueError("data must hold three equally long, non-empty arrays (t, x, level)")
    return t, x, y


def sensor_heights(data) -> Optional[np.ndarray]:
    """The heights ``y[M]`` (m) of a data dict's pressure points (key "y": finite for a
    pressure sensor at (x, y), whose "level" is its piezometric level y + p/(ρ0 g); NaN for a
    water level), or None where the data hold levels only."""
    if not isinstance(data, dict) or "y" not in data:
        return None
    y = np.asarray(data["y"], float).ravel()
    return y if np.isfinite(y).any() else None


class Objective:
    """The calibration loss of a scene against measured levels, compiled once.

    L(θ) = (1/Σw) Σ_p w_p (level(x_p, t_p; v(θ)) − y_p)², v(θ) the transformed parameters
    (module docstring). `evaluate` gives the loss and its gradient in natural units;
    `calibrate` runs the optax loop. Building one `Objective` and using it for a landscape
    and a calibration compiles the rollout and its gradient once.

    Args: as `calibrate`.
    """

    def __init__(self, scene_or_case, data, params0: Optional[Params] = None,
                 parameters: Sequence[str] = ("beta", "mu"), bounds: Optional[dict] = None,
                 checkpoint: str = "sqrt", weights=None, rollout_kwargs: Optional[dict] = None,
                 secant_step: Optional[float] = None, secant: str = "forward"):
        if secant_step is not None and not (isinstance(secant_step, (int, float))
                                            and not isinstance(secant_step, bool)
                                            and math.isfinite(secant_step) and secant_step > 0):
            raise ValueError(f"secant_step = {secant_step!r}: allowed None (forward-mode "
                             "tangents) or a step in θ > 0 (e.g. 0.5)")
        if secant not in SECANTS:
            raise ValueError(f"secant = {secant!r}: allowed {', '.join(SECANTS)}")
        self.secant_step = None if secant_step is None else float(secant_step)
        self.secant = secant
        multi = isinstance(scene_or_case, (list, tuple)) or hasattr(scene_or_case, "scenes")
        if multi:  # several experiments: one BatchRollout (`_rollout.BatchRollout`)

            batch = (scene_or_case if isinstance(scene_or_case, SceneBatch)
                     else stack_scenes([_resolve(s) for s in scene_or_case]))
            if not isinstance(data, (list, tuple)) or len(data) != batch.n:
                raise ValueError(f"{batch.n} experiments need a list of {batch.n} data sets "
                                 f"(one (t, x, level) per experiment), got "
                                 f"{type(data).__name__}"
                                 + (f" of {len(data)}" if isinstance(data, (list, tuple))
                                    else ""))
            points = [as_points(d) for d in data]
            with_sensors = [i for i, d in enumerate(data) if sensor_heights(d) is not None]
            if with_sensors:
                raise ValueError(f"experiment(s) {with_sensors} hold pressure points; a joint "
                                 "calibration of several experiments reads levels only "
                                 "(calibrate a pressure series on its own)")
            scene = batch.scenes[0]
        else:
            scene = _resolve(scene_or_case)
        params0 = scene.params if params0 is None else params0
        parameters = tuple(parameters)
        fields = [f.name for f in dataclasses.fields(Params)]
        if not parameters:
            raise ValueError("no parameters to calibrate")
        for name in parameters:
            if name not in fields:
                raise ValueError(f"unknown parameter {name!r}; Params fields: "
                                 f"{', '.join(fields)}")
        if "beta" in parameters and scene.config.free_surface == "hard":
            raise ValueError("cannot calibrate beta with the hard free-surface rule (11): "
                             "d(loss)/d(beta) is zero almost everywhere; use "
                             "SceneConfig(free_surface='smooth')")
        if "beta" in parameters and scene.config.free_surface == "kernel":
            raise ValueError("cannot calibrate beta with free_surface = 'kernel': that scheme "
                             "detects no free surface, so beta has no effect; calibrate other "
                             "parameters (e.g. parameters=('mu',)) or use free_surface='smooth'")
        bnds = dict(DEFAULT_BOUNDS)
        bnds.update(bounds or {})
        self.transforms = {n: _Transform(*map(float, bnds.get(n, (-math.inf, math.inf))))
                           for n in parameters}
        self.weights = None if weights is None else np.asarray(weights, float).ravel()
        self.scene, self.params0, self.parameters = scene, params0, parameters
        if multi:
            self.t, self.x, self.y = (np.concatenate(v) for v in zip(*points))
            self.rollout = BatchRollout(batch, [(t, x) for t, x, _ in points],
                                        shared=parameters, checkpoint=checkpoint,
                                        **(rollout_kwargs or {}))
        else:
            self.t, self.x, self.y = as_points(data)
            self.rollout = Rollout(scene, self.t, self.x, checkpoint=checkpoint,
                                   params=params0, y_obs=sensor_heights(data),
                                   **(rollout_kwargs or {}))
        if self.weights is not None and self.weights.shape != self.y.shape:
            raise ValueError(f"weights has {self.weights.size} entries for {self.y.size} "
                             "data points")
        ro, dtype = self.rollout, self.rollout.dtype
        y = jnp.asarray(self.y, dtype)
        wt = jnp.ones_like(y) if weights is None else jnp.asarray(self.weights, dtype)

        def value(theta, state, nbrs):
            lv, info = ro.levels(self.params(theta=theta), state, nbrs)
            return jnp.sum(wt * (lv - y) ** 2) / jnp.sum(wt), (lv, info)

        self._vg = jax.jit(jax.value_and_grad(value, has_aux=True))
        root_w = jnp.sqrt(wt / jnp.sum(wt))

        def residuals(theta, state, nbrs):
            lv, info = ro.levels(self.params(theta=theta), state, nbrs)
            r = root_w * (lv - y)  # loss = Σ r²
            return r, (r, lv, info)

        def jacobian(theta, state, nbrs):
            # forward mode, one tangent per parameter (vmapped): memory independent of the
            # number of steps. Under vmap the primal outputs come back batched (identical
            # copies); keep the first, OR the codes.
            names = self.parameters
            basis = [{m: jnp.asarray(float(m == n), dtype) for m in names} for n in names]
            tangents = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *basis)

            def one(tangent):
                _, dr, aux = jax.jvp(lambda th: residuals(th, state, nbrs), (theta,),
                                     (tangent,), has_aux=True)
                return dr, aux

            dr, (r, lv, info) = jax.vmap(one)(tangents)
            code = jax.lax.reduce(info.code, jnp.asarray(0, info.code.dtype), jax.lax.bitwise_or,
                                  (0,))
            info = jax.tree_util.tree_map(lambda v: v[0], info)
            info = dataclasses.replace(info, code=code)
            return {n: dr[i] for i, n in enumerate(names)}, (r[0], lv[0], info)

        self._jac = jax.jit(jacobian)
        self._res = jax.jit(residuals)

    # -- parameter maps --------------------------------------------------------------------
    def theta(self, values: dict) -> dict:
        """Unconstrained θ of parameter values (missing names: the start values)."""
        v = {n: values.get(n, getattr(self.params0, n)) for n in self.parameters}
        return {n: jnp.asarray(self.transforms[n].inverse(v[n]), self.rollout.dtype)
                for n in self.parameters}

    def values(self, theta: dict) -> dict:
        return {n: float(self.transforms[n].forward(theta[n])) for n in self.parameters}

    def params(self, values: Optional[dict] = None, theta: Optional[dict] = None) -> Params:
        """`Params` at natural `values` (floats) or at unconstrained `theta` (traceable)."""
        dtype = self.rollout.dtype
        if theta is not None:
            return self.params0.replace(**{n: self.transforms[n].forward(theta[n]).astype(dtype)
                                           for n in self.parameters})
        return self.params0.replace(**{n: jnp.asarray(v, dtype) for n, v in values.items()})

    # -- evaluation ------------------------------------------------------------------------
    def evaluate_theta(self, theta: dict, what: str = "objective"):
        """``(loss, dL/dθ, levels, info)`` at θ, with the rollout checked."""
        (loss, (lv, info)), g = self._vg(theta, self.rollout.state, self.rollout.nbrs)
        self.rollout.check(info, what)
        return float(loss), {n: float(g[n]) for n in self.parameters}, np.asarray(lv), info

    def evaluate(self, values: Optional[dict] = None):
        """``(loss, {name: dL/dvalue}, levels, info)`` at natural parameter values."""
        theta = self.theta(values or {})
        loss, g, lv, info = self.evaluate_theta(theta)
        return loss, self._natural(theta, g), lv, info

    def residual_jacobian(self, theta: dict, what: str = "objective"):
        """``(loss, r[M], J{name: [M]}, levels, info)``: weighted residuals r (loss = Σ r²) and
        their Jacobian in θ: by forward mode (one tangent per parameter), or with
        `secant_step` h the one-sided secant (r(θ + h e_n) − r(θ)) / h (decisions.md D16)."""
        if self.secant_step is not None:
            loss, r, lv, info = self.residuals(theta, what)
            return loss, r, self.secant_jacobian(theta, r, what), lv, info
        jac, (r, lv, info) = self._jac(theta, self.rollout.state, self.rollout.nbrs)
        self.rollout.check(info, what)
        r = np.asarray(r)
        return (float(np.sum(r * r)), r, {n: np.asarray(jac[n]) for n in self.parameters},
                np.asarray(lv), info)

    def residuals(self, theta: dict, what: str = "objective"):
        """``(loss, r[M], levels, info)``: one forward rollout, no derivative."""
        r, (_, lv, info) = self._res(theta, self.rollout.state, self.rollout.nbrs)
        self.rollout.check(info, what)
        r = np.asarray(r)
        return float(np.sum(r * r)), r, np.asarray(lv), info

    def secant_jacobian(self, theta: dict, r, what: str = "objective",
                        step: Optional[float] = None, scheme: Optional[str] = None) -> dict:
        """The residuals' slope over a step h = `step` (default `secant_step`) in θ (for a
        parameter bounded below, θ = ln(v − lo): h = 0.5 is a 65 % change), per parameter:
        ``(r(θ + h e_n) − r(θ)) / h`` (`scheme` "forward", one rollout per parameter) or
        ``(r(θ + h e_n) − r(θ − h e_n)) / 2h`` ("central", two). The slope over h, not at a
        point: in long rollouts whose tangents grow with the steps (an impact, a bore), or
        where the loss is rough on a scale below h (β's classification switches), it is the
        trend a step of that size sees; the central one sees it on both sides of θ (D16)."""
        h = self.secant_step if step is None else float(step)
        scheme = self.secant if scheme is None else scheme
        if h is None:
            raise ValueError("secant_jacobian needs a step (Objective(secant_step=...))")
        if scheme not in SECANTS:
            raise ValueError(f"secant scheme {scheme!r}: allowed {', '.join(SECANTS)}")
        jac = {}
        for n in self.parameters:
            up = dict(theta)
            up[n] = theta[n] + h
            _, r_up, _, _ = self.residuals(up, f"{what}, secant in {n}")
            if scheme == "forward":
                jac[n] = (r_up - np.asarray(r)) / h
                continue
            down = dict(theta)
            down[n] = theta[n] - h
            _, r_down, _, _ = self.residuals(down, f"{what}, secant in {n}")
            jac[n] = (r_up - r_down) / (2.0 * h)
        return jac

    def identifiability(self, result: CalibrationResult) -> dict:
        """`identifiability` at the start and at the calibrated values of `result`:
        ``{"start": report, "calibrated": report}``.

        Reuses the Jacobians a Gauss-Newton run formed (`CalibrationResult.jacobian_before`,
        `jacobian_after`); after an optax run, which forms none, it evaluates them (two
        forward-mode rollouts with one tangent per parameter). Points of weight 0 (held out
        of the fit) are left out. The residuals are whitened, √(Σw) r_p = √w_p (level −
        measured) (m), so σ is the RMS misfit (dof-corrected) and JᵀJ the sum over the
        points. Each report holds ``values``, ``standard_errors`` (natural units, linearised:
        se_θ · dv/dθ), ``theta`` (`identifiability` in the optimiser's θ) and ``relative``
        (in d ln v: J scaled by v / (dv/dθ); None where a value is 0), whose eigenvalues and
        direction errors read as relative changes (0.01 = 1 %).
        """
        start = {n: float(result.value_history[n][0]) for n in self.parameters}
        out = {}
        for key, values, jac, r in (
                ("start", start, result.jacobian_before, result.residuals_before),
                ("calibrated", result.values, result.jacobian_after, result.residuals_after)):
            theta = self.theta(values)
            if jac is None:
                _, r, jac, _, _ = self.residual_jacobian(theta, f"identifiability ({key})")
            out[key] = self._identifiability_at(theta, r, jac)
        return out

    def _identifiability_at(self, theta, r, jac) -> dict:
        names = self.parameters
        w = np.ones(len(self.y)) if self.weights is None else self.weights
        keep, scale = w > 0, math.sqrt(float(np.sum(w)))
        jm = np.stack([np.asarray(jac[n], float) for n in names], axis=1)[keep] * scale
        rr = np.asarray(r, float)[keep] * scale
        rcond = max(jm.shape) * float(np.finfo(self.rollout.dtype).eps)
        vals = self.values(theta)
        dv = np.array([float(jax.grad(self.transforms[n].forward)(theta[n])) for n in names])
        in_theta = identifiability(jm, rr, names, rcond)
        v = np.array([vals[n] for n in names])
        relative = (identifiability(jm * (v / dv), rr, names, rcond) if np.all(v != 0)
                    else None)
        return dict(values=vals, standard_errors=dict(zip(
            names, (in_theta["standard_errors"] * np.abs(dv)).tolist())),
            theta=in_theta, relative=relative)

    def _natural(self, theta, g):
        # chain rule: dL/dv = (dL/dθ) / (dv/dθ)
        return {n: g[n] / float(jax.grad(self.transforms[n].forward)(theta[n]))
                for n in self.parameters}

    # -- optimisation ----------------------------------------------------------------------
    def calibrate(self, optimizer=None, steps: int = 40, progress: bool | Callable = True,
                  learning_rate: float = 0.1, start: Optional[dict] = None
                  ) -> CalibrationResult:
        """The optax loop of `calibrate` on this objective (start: the params0 values unless
        `start` overrides some)."""

        if isinstance(optimizer, str):
            if optimizer not in ("gauss-newton", "levenberg-marquardt"):
                raise ValueError(f"optimizer = {optimizer!r}: an optax GradientTransformation "
                                 "or 'gauss-newton'")
            return self._gauss_newton(steps, progress, start)
        parameters = self.parameters
        opt = optax.adam(learning_rate) if optimizer is None else optimizer
        theta = self.theta(dict(start or {}))
        opt_state = opt.init(theta)
        hist = _History(self, progress)
        for it in range(steps + 1):
            loss, g_theta, lv, _ = self.evaluate_theta(theta, f"calibration iterate {it}")
            grads = hist.record(theta, loss, g_theta, lv, it, "iterate")
            if it == steps:
                break
            if not all(math.isfinite(g_theta[n]) for n in parameters):
                raise FloatingPointError(f"non-finite gradient at iterate {it}: {grads}")
            g = {n: jnp.asarray(g_theta[n], self.rollout.dtype) for n in parameters}
            updates, opt_state = opt.update(g, opt_state, theta)
            theta = optax.apply_updates(theta, updates)
        return hist.result(len(hist.loss))

    def _gauss_newton(self, steps, progress, start, lam=1e-2, max_step=1.5, xtol=1e-7):
        """Levenberg-Marquardt on the residuals with forward-mode Jacobians (or secants).

        Each evaluation is one forward run with P tangents; with `secant_step` one forward
        run, and P (central: 2P) more where the step is accepted (and at the start). A trial step
        δ = −(JᵀJ + λ diag JᵀJ)⁻¹ Jᵀr (|δ| capped at a trust radius in θ, at most
        `max_step`) is accepted if it lowers the loss (λ /= 3, the radius doubles up to
        `max_step`), else rejected (λ *= 4, the radius halves to below the step just tried:
        a capped step is never tried twice). Stops after `steps` evaluations, when an
        accepted step is below `xtol` in every θ, or when λ exceeds 1e8.
        """
        parameters = self.parameters
        theta = self.theta(dict(start or {}))
        hist = _History(self, progress)

        def record(theta, loss, r, jac, lv, it, tag):
            g_theta = {n: 2.0 * float(np.dot(jac[n], r)) for n in parameters}
            hist.record(theta, loss, g_theta, lv, it, "evaluation", tag, jacobian=(jac, r))

        loss, r, jac, lv, _ = self.residual_jacobian(theta, "calibration start")
        record(theta, loss, r, jac, lv, 0, "start")
        evaluations = 1
        radius = max_step
        while evaluations <= steps:
            jm = np.stack([jac[n] for n in parameters], axis=1)
            a = jm.T @ jm
            g = jm.T @ r
            d = np.diag(a).copy()
            d[d <= 0] = 1.0
            delta = np.linalg.solve(a + lam * np.diag(d), -g)
            size = float(np.max(np.abs(delta)))
            if size > radius:
                delta *= radius / size
            trial = {n: theta[n] + delta[i] for i, n in enumerate(parameters)}
            what = f"calibration evaluation {evaluations}"
            if self.secant_step is None:
                loss_t, r_t, jac_t, lv_t, _ = self.residual_jacobian(trial, what)
            else:  # the secant's P further rollouts only where the trial is kept
                loss_t, r_t, lv_t, _ = self.residuals(trial, what)
            evaluations += 1
            if loss_t < loss:
                if self.secant_step is not None:
                    jac_t = self.secant_jacobian(trial, r_t, what)
                theta, loss, r, jac = trial, loss_t, r_t, jac_t
                lam = max(lam / 3.0, 1e-9)
                radius = min(max_step, 2.0 * radius)
                record(theta, loss, r, jac, lv_t, evaluations - 1, f"accepted, lambda {lam:.1e}")
                if float(np.max(np.abs(delta))) < xtol:
                    break
            else:
                lam *= 4.0
                radius = 0.5 * min(radius, float(np.max(np.abs(delta))))
                if progress and not callable(progress):
                    print(f"[calibrate] evaluation {evaluations - 1:3d} (rejected): loss = "
                          f"{loss_t:.6e} m²; lambda -> {lam:.1e}", flush=True)
                if lam > 1e8:
                    break
        return hist.result(evaluations)


class _History:
    """What an optimisation loop records per accepted iterate, its progress lines, and the
    `CalibrationResult` built from them (the best iterate, not the last)."""

    def __init__(self, objective, progress):
        self.objective, self.progress = objective, progress
        names = objective.parameters
        self.loss, self.levels = [], []
        self.values = {n: [] for n in names}
        self.grads = {n: [] for n in names}
        self.jacobians = []
        self.t0 = _time.perf_counter()

    def record(self, theta, loss, g_theta, levels, it, label, tag=None, jacobian=None):
        """Record an iterate (with ``jacobian = (J, r)`` where the loop formed them); returns
        its gradient in the parameters' natural units."""
        obj = self.objective
        vals, grads = obj.values(theta), obj._natural(theta, g_theta)
        self.loss.append(loss)
        self.levels.append(levels)
        self.jacobians.append(jacobian)
        for n in obj.parameters:
            self.values[n].append(vals[n])
            self.grads[n].append(grads[n])
        if callable(self.progress):
            self.progress(it, loss, vals, grads)
        elif self.progress:
            shown = ", ".join(f"{n} = {vals[n]:.6g}" for n in obj.parameters)
            what = f"{label} {it:3d}" + (f" ({tag})" if tag else "")
            print(f"[calibrate] {what}: loss = {loss:.6e} m², RMS misfit = "
                  f"{math.sqrt(loss) * 1e3:.3f} mm; {shown} "
                  f"({_time.perf_counter() - self.t0:.0f} s)", flush=True)
        return grads

    def result(self, evaluations: int) -> CalibrationResult:
        obj, loss = self.objective, self.loss
        best = int(np.argmin(loss))
        values = {n: self.values[n][best] for n in obj.parameters}
        (j0, r0), (j1, r1) = (self.jacobians[i] or (None, None) for i in (0, best))
        return CalibrationResult(
            values=values, params=obj.params(values), loss_history=np.asarray(loss),
            value_history={n: np.asarray(v) for n, v in self.values.items()},
            grad_history={n: np.asarray(v) for n, v in self.grads.items()},
            gradients={n: self.grads[n][best] for n in obj.parameters},
            misfit_before=math.sqrt(loss[0]), misfit_after=math.sqrt(loss[best]),
            loss_before=loss[0], loss_after=loss[best], best_iteration=best,
            n_steps=obj.rollout.n_steps, wall_time=_time.perf_counter() - self.t0,
            levels_before=self.levels[0], levels_after=self.levels[best],
            evaluations=evaluations, jacobian_before=j0, jacobian_after=j1,
            residuals_before=r0, residuals_after=r1)


def calibrate(scene_or_case, data, params0: Optional[Params] = None,
              parameters: Sequence[str] = ("beta", "mu"), optimizer=None, steps: int = 40,
              bounds: Optional[dict] = None, checkpoint: str = "sqrt", weights=None,
              progress: bool | Callable = True, rollout_kwargs: Optional[dict] = None,
              learning_rate: float = 0.1, secant_step: Optional[float] = None,
              secant: str = "forward") -> CalibrationResult:
    """Calibrate `parameters` of `Params` by gradient against measured levels.

    Args:
      scene_or_case: a `Scene`, or a case name ("spheric_test5"); or several experiments
        calibrated at once: a list of scenes sharing one `SceneConfig` (or a `SceneBatch`),
        run as one vmapped rollout (`_rollout.BatchRollout`; sharded over the local
        devices when there are several). The calibrated parameters are shared; every other
        `Params` field stays each experiment's own. The loss pools all their points.
      data: measured points ``(t[M] s, x[M] m, level[M] m)`` (see `as_points`), or a dict
        with keys t, x, level and optionally y, the heights of pressure sensors whose "level"
        is the piezometric level y + p/(ρ0 g) (`sensor_heights`, `case_data_points`); for
        several experiments a list with one set of levels per experiment.
      params0: start values (default: the scene's params). The scene must use the smooth
        surface rule if "beta" is calibrated: with the hard rule (11) d(loss)/dβ = 0 almost
        everywhere, and this raises ValueError.
      parameters: names of `Params` fields to calibrate.
      optimizer: an optax GradientTransformation (default ``optax.adam(learning_rate)``),
        acting on the unconstrained θ of the module docstring.
      steps: optimizer updates (the loop evaluates steps + 1 iterates).
      bounds: ``{name: (lo, hi)}`` overriding `DEFAULT_BOUNDS` (β ∈ (0.5, 0.99), μ > 0);
        other parameters default to (−inf, inf).
      checkpoint: rollout checkpointing policy ("none", "step", "sqrt").
      weights: optional per-point weights w_p of the loss.
      progress: print a line per iterate (True), stay quiet (False), or a callable
        ``progress(iteration, loss, values, grads)``.
      rollout_kwargs: passed to `Rollout` (dt_max, capacity_factor, level_width, bed, ...).
      secant_step: None (default): Gauss-Newton's Jacobian by forward mode; a step h in θ:
        the secant over h, for long rollouts whose tangents grow with the steps and losses
        rough on a scale below h (decisions.md D16).
      secant: "forward" (default), (r(θ + h e_n) − r(θ)) / h, one rollout per parameter; or
        "central", (r(θ + h e_n) − r(θ − h e_n)) / 2h, two (the twin experiment's three
        starts converge with it, D16).

    Returns a `CalibrationResult` holding the evaluated iterate with the lowest loss. The
    loss is the mean squared level misfit (m²) at the data points, the misfit its root (m);
    a rollout that overflows a table or fails raises `RolloutError`.
    """
    obj = Objective(scene_or_case, data, params0, parameters, bounds, checkpoint, weights,
                    rollout_kwargs, secant_step, secant)
    return obj.calibrate(optimizer, steps, progress, learning_rate)


# -- identifiability and the held-out split (issue 31) ----------------------------------------

def identifiability(jac, residuals, names: Optional[Sequence[str]] = None,
                    rcond: Optional[float] = None) -> dict:
    """What a least-squares fit can tell about its parameters, from its Jacobian.

    The linearised model r(p + δ) ≈ r + J δ with independent residual errors of equal
    variance σ² (weighted residuals: √w_p times the misfit) gives

        JᵀJ = V diag(λ) Vᵀ                      (λ descending; the Gauss-Newton Hessian / 2)
        σ² = rᵀr / (M − rank)                    (the residual variance, M points)
        C = σ² (JᵀJ)⁺                            (covariance; ⁺ the pseudo-inverse)
        se_i = √C_ii,  ρ_ij = C_ij / √(C_ii C_jj)

    An eigenvector v_k is a combination of the parameters; the data fix it to ±σ/√λ_k (one
    standard deviation). A λ_k at or below the rank tolerance (singular values of J below
    `rcond` · the largest) is a combination the data cannot see: the rank is deficient, the
    standard errors of the parameters that enter it are infinite, and the correlations come
    from the pseudo-inverse (two exactly collinear parameters: ρ = ±1). The report is
    independent of a common scale of J and r (the covariance is), so J and r may be weighted
    by any constant.

    Pure numpy. J is decomposed by an SVD rather than forming JᵀJ: λ = s² (s the singular
    values of J) is then resolved down to about eps² · λ_max, where an eigensolver of JᵀJ
    loses what is below eps · λ_max.

    Args:
      jac: [M, P] Jacobian of the residuals w.r.t. the P parameters.
      residuals: [M] residuals at the linearisation point (for σ²).
      names: P parameter names (default "p0", "p1", ...).
      rcond: rank tolerance on the singular values of J relative to the largest (default
        max(M, P) · float64 eps, numpy's `matrix_rank` rule).

    Returns a dict: names, points (M), rank, rank_deficient, eigenvalues [P] (of JᵀJ,
    descending), eigenvectors [P][P] (row k = v_k, its largest component positive),
    direction_errors [P] (σ/√λ_k; inf where λ_k is below the tolerance), condition_number
    (λ_max/λ_min; inf when singular), sigma (√σ², nan when M ≤ rank), standard_errors [P]
    (inf for a parameter in an unseen combination, nan without σ), correlation [P][P] (nan
    for a parameter with no effect at all).

    Example:
      >>> r = identifiability(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]), np.zeros(3))
      >>> r["eigenvalues"]   # JᵀJ = [[2, 1], [1, 2]]
      array([3., 1.])
    """
    jm = np.asarray(jac, float)
    r = np.asarray(residuals, float).ravel()
    if jm.ndim != 2 or jm.shape[0] != r.size:
        raise ValueError(f"jac must be [M, P] with M = {r.size} residuals, got {jm.shape}")
    m, p = jm.shape
    names = [f"p{i}" for i in range(p)] if names is None else list(names)
    if len(names) != p:
        raise ValueError(f"{len(names)} names for {p} parameters")
    if not (np.all(np.isfinite(jm)) and np.all(np.isfinite(r))):
        raise ValueError("the Jacobian or the residuals are not finite")
    rcond = max(m, p) * np.finfo(float).eps if rcond is None else float(rcond)
    padded = np.vstack([jm, np.zeros((max(p - m, 0), p))])  # M < P: V still P × P
    _, s, vt = np.linalg.svd(padded, full_matrices=False)
    seen = s > rcond * s[0] if s.size and s[0] > 0 else np.zeros(p, bool)
    rank = int(np.count_nonzero(seen))
    lam = s * s
    vt = vt * np.where(vt[np.arange(p), np.argmax(np.abs(vt), axis=1)] < 0, -1.0, 1.0)[:, None]
    dof = m - rank
    sigma2 = float(r @ r) / dof if dof > 0 else math.nan
    inv = np.where(seen, 1.0 / np.where(seen, lam, 1.0), 0.0)
    pinv = (vt.T * inv) @ vt  # (JᵀJ)⁺
    d = np.diag(pinv).copy()
    unseen = vt[~seen]  # rows: the combinations the data cannot see
    touches = (np.max(np.abs(unseen), axis=0) > 1e-8 if unseen.size
               else np.zeros(p, bool))
    se = np.where(touches, math.inf, np.sqrt(sigma2 * d))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = pinv / np.sqrt(np.outer(d, d))
    corr[np.outer(d, d) <= 0] = math.nan
    np.fill_diagonal(corr, np.where(d > 0, 1.0, math.nan))
    corr = np.clip(corr, -1.0, 1.0)
    with np.errstate(divide="ignore"):
        direction = np.where(seen, math.sqrt(sigma2) / np.sqrt(np.where(seen, lam, 1.0)),
                             math.inf)
    cond = float(lam[0] / lam[-1]) if rank == p and p else math.inf
    return dict(names=names, points=m, rank=rank, rank_deficient=rank < p, eigenvalues=lam,
                eigenvectors=vt, direction_errors=direction, condition_number=cond,
                sigma=math.sqrt(sigma2), standard_errors=se, correlation=corr)


HOLDOUT_FORMS = ("t=T1,T2,... (snapshot times in the data)", "t>T or t<T (a time window)",
                 "x=X1,X2,... (gauge or station positions in the data)",
                 "x>X or x<X (a reach)")


def parse_holdout(spec: str):
    """``(variable, operator, values)`` of one --holdout SPEC: "t=0.3,0.5", "t>1.2",
    "t<0.4", "x=1.5,2.0", "x>0.6", "x<0.6" (s, m). Raises ValueError naming the problem and
    the allowed forms (`HOLDOUT_FORMS`)."""
    allowed = "allowed: " + "; ".join(HOLDOUT_FORMS)
    text = str(spec).strip().replace(" ", "")
    at = [i for i, c in enumerate(text) if c in "=<>"]
    if not at:
        raise ValueError(f"--holdout {spec!r}: no '=', '>' or '<'; {allowed}")
    var, op, raw = text[:at[0]], text[at[0]], text[at[0] + 1:]
    if var not in ("t", "x"):
        raise ValueError(f"--holdout {spec!r}: {var!r} is not t or x; {allowed}")
    items = raw.split(",") if op == "=" else [raw]
    values = []
    for item in items:
        try:
            v = float(item)
        except ValueError:
            v = math.nan
        if not math.isfinite(v):
            raise ValueError(f"--holdout {spec!r}: {item!r} is not a (finite) number; "
                             f"{allowed}")
        values.append(v)
    return var, op, tuple(values)


def _listing(v, unit):
    u = np.unique(v)
    if u.size <= 12:
        return ", ".join(f"{a:g}" for a in u) + f" {unit}"
    return f"{u.size} values from {u[0]:g} to {u[-1]:g} {unit} (use a window, e.g. > or <)"


def holdout_mask(specs, t, x, atol: float = 1e-9) -> np.ndarray:
    """Which points ``(t[M], x[M])`` the --holdout SPECs (`parse_holdout`; several: their
    union) hold out of the fit: True = held out. "=" matches values present in the data
    (within `atol`), ">" and "<" are strict. Raises ValueError when a listed value is not in
    the data (naming the data's values), when a SPEC selects no point, or when the fit or
    the held-out set would be empty. No SPEC: nothing is held out."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    specs = [specs] if isinstance(specs, str) else list(specs)
    mask = np.zeros(t.shape, bool)
    for spec in specs:
        var, op, values = parse_holdout(spec)
        col, unit = (t, "s") if var == "t" else (x, "m")
        name = "times" if var == "t" else "positions"
        if op == "=":
            sel = np.zeros(col.shape, bool)
            for v in values:
                hit = np.abs(col - v) <= atol
                if not hit.any():
                    raise ValueError(f"--holdout {spec!r}: no data point at {var} = {v:g} "
                                     f"{unit}; the data's {name}: {_listing(col, unit)}")
                sel |= hit
        else:
            sel = col > values[0] if op == ">" else col < values[0]
            if not sel.any():
                raise ValueError(f"--holdout {spec!r} holds out no point; the data's {name}: "
                                 f"{_listing(col, unit)}")
        mask |= sel
    if mask.all():
        raise ValueError(f"--holdout {', '.join(specs)} holds out all {mask.size} points: "
                         "nothing is left to fit")
    return mask


def misfit_summary(computed, measured, bed=0.0) -> dict:
    """RMS level misfit (m) and eq. (22) error (`_validate.relative_error`, a fraction, of
    the depth above `bed`: a level's own value on the flat-bed tables, the depth for "depth"
    data, as `_validate.compare` has it) of levels at measured points: ``dict(points,
    rms_m, eq22_mean, eq22_max)`` (nan without points)."""
    c, y = np.asarray(computed, float), np.asarray(measured, float)
    b = np.broadcast_to(np.asarray(bed, float), y.shape)
    if y.size == 0:
        return dict(points=0, rms_m=math.nan, eq22_mean=math.nan, eq22_max=math.nan)
    err = relative_error(c - b, y - b)
    return dict(points=int(y.size), rms_m=float(np.sqrt(np.mean((c - y) ** 2))),
                eq22_mean=float(err.mean()), eq22_max=float(err.max()))


# -- SPHERIC Test 5 (Janosi et al. 2004), wet-bed dam break --------------------------------------

SPHERIC5_FILE = "spheric_test5_janosi_2004_d38_profiles.csv"


def spheric_test5_data(snapshots=None, drop_overturned=True):
    """The measured SPHERIC Test 5 profiles as points ``dict(t, x, level, k)`` in s and m.

    Points in overturned parts of a profile (`overturned`) are dropped by default: the
    smooth level is a depth (area per length), not an upper surface.
    """

    d = read_csv(SPHERIC5_FILE, required=("k", "t_s", "x_cm", "y_cm"))
    keep = np.ones(len(d["k"]), bool)
    if drop_overturned:
        for k in np.unique(d["k"]):
            m = np.flatnonzero(d["k"] == k)
            keep[m] &= ~overturned(d["x_cm"][m])
    if snapshots is not None:
        keep &= np.isin(d["k"], np.asarray(snapshots))
    return dict(t=d["t_s"][keep], x=d["x_cm"][keep] / 100.0, level=d["y_cm"][keep] / 100.0,
                k=d["k"][keep].astype(int))


def case_data_points(case, t_end: Optional[float] = None) -> dict:
    """The measured levels a case lists (``[outputs] data`` of kind "level", "depth" and
    "profiles") and its pressure series (kind "pressure") as calibration points ``dict(t, x,
    level, source, bed, y)`` (s, m, m, file name, m, m), with the selection of
    `_validate.compare`: t ≤ t_end (and the entry's t_max), x inside the channel (and ≤
    x_max), "level" and "depth" depths > 2 dr, "pressure" P ≥ its p_min. A depth becomes a
    level: + the bed elevation at x, which ``bed`` holds, 0 for the other level kinds, so that
    eq. (22) divides by the measured quantity (`misfit_summary`); overturned parts of
    digitised profiles are dropped (the smooth level is a depth). A pressure P = p/(ρ0 g H)
    at the entry's probe (x_p, y_p) becomes the sensor's piezometric level y_p + P·H (m):
    ``x`` = x_p, ``y`` = ``bed`` = y_p, so that the loss stays in metres and eq. (22) divides
    by the measured pressure, as the validator does (``y`` is NaN for a level; the rollout
    reads `_reading.probe_pressure` where it is finite). A rollout of the case's scene reads
    its levels above the same bed (`_rollout.scene_bed`, its gauge's default).
    Raises ValueError naming the case when nothing is left."""

    t_end = case.t_end if t_end is None else float(t_end)
    ts, xs, ys, src, beds, heights = [], [], [], [], [], []
    for entry in case["outputs"]["data"]:
        if entry["kind"] == "pressure":
            t, p = pressure_points(case, entry, t_end)
            x_p, y_p = np.asarray(case["outputs"]["probes"], float).reshape(-1, 2)[entry["probe"]]
            x, bed, y = np.full_like(t, x_p), np.full_like(t, y_p), y_p + p * entry["H"]
            heights.append(np.full_like(t, y_p))
        elif entry["kind"] in ("level", "depth", "profiles"):
            t, x, y = data_points(case, entry, t_end, drop_overturned=True)
            bed = (bed_elevation(bed_polyline(case), x) if entry["kind"] == "depth"
                   else np.zeros_like(x))
            y = y + bed
            heights.append(np.full_like(t, np.nan))
        else:
            continue
        beds.append(bed)
        ts.append(t)
        xs.append(x)
        ys.append(y)
        src += [entry["file"]] * len(t)
    n = sum(len(v) for v in ts)
    if n == 0:
        kinds = sorted({e["kind"] for e in case["outputs"]["data"]}) or ["none"]
        raise ValueError(f"case {case.name!r} has no measured levels or pressures to calibrate "
                         f"against up to t = {t_end:g} s (its data kinds: {', '.join(kinds)}; "
                         "calibration needs 'level', 'depth', 'profiles' or 'pressure' data)")
    return dict(t=np.concatenate(ts), x=np.concatenate(xs), level=np.concatenate(ys),
                source=np.asarray(src), bed=np.concatenate(beds), y=np.concatenate(heights))


def _resolve(scene_or_case):
    """A scene, or the scene of the case file a name or path gives (`load_case`; a case's
    own resolution: use ``load_case(name, **{"resolution.dr": ...}).build()`` for another)."""
    if isinstance(scene_or_case, (str, pathlib.Path)):
        return load_case(scene_or_case).build()
    return scene_or_case
