"""Particle state and calibratable parameters, the two pytrees every stage works on.

`ParticleState` holds everything that changes during a run, as arrays with a fixed particle
capacity ``N`` (fluid + wall + dummy, including fluid that has left through an open end).
`Params` holds the physics a user may calibrate; it is passed to the step as an argument, so a
new β or μ is a new value, never a new compilation.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


class Kind(enum.IntEnum):
    """Particle kinds (values stored in `ParticleState.kind`)."""

    FLUID = 0
    WALL = 1  # one line on each solid boundary; the PPE is solved on it (Neumann)
    DUMMY = 2  # two lines behind the wall line; copy the pressure of their wall particle


def _pytree(cls):
    """Frozen dataclass registered as a pytree; fields with metadata static=True are aux data."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls


@_pytree
class ParticleState:
    """State of all particles at time `time`.

    Attributes:
      position: ``[N, 2]`` positions (m).
      velocity: ``[N, 2]`` velocities (m/s); zero on walls and dummies (no slip).
      pressure: ``[N]`` pressure (Pa) from the last projection; dummies hold their wall's value.
      density: ``[N]`` intermediate summation density ρ* of the last step (kg/m³), eq. (16).
      rho_ref: ``[N]`` per-particle reference density (ρ0)_i of eqs. (11) and (19).
      kind: ``[N]`` int32 `Kind` values.
      active: ``[N]`` bool; False for fluid that has left the domain (it then costs nothing and
        never re-enters).
      mirror: ``[N]`` int32; for a dummy the index of the wall particle whose pressure it copies,
        for every other particle its own index.
      normal: ``[N, 2]`` unit normal of the wall at a wall or dummy particle, pointing into
        the solid (mitred at corners); zero for fluid. Used by the wall guard.
      time: ``[]`` simulated time (s).
      dt: ``[]`` time step for the next step, eq. (10) (s).
      step: ``[]`` int32 number of steps taken.
    """

    position: Array
    velocity: Array
    pressure: Array
    density: Array
    rho_ref: Array
    kind: Array
    active: Array
    mirror: Array
    normal: Array
    time: Array
    dt: Array
    step: Array

    @property
    def n(self) -> int:
        return self.position.shape[0]

    @property
    def is_fluid(self) -> Array:
        return self.kind == Kind.FLUID


@_pytree
class Params:
    """Calibratable physics, passed to every step as an argument (a new value never recompiles).

    Attributes:
      beta: free-surface threshold β of eq. (11): ρ*_i < β (ρ0)_i marks a free-surface particle.
        Default 0.7, the flood scheme's: its operator carries the free surface (the cut part of
        each support at P = 0), and rule (11) catches only what has too little support for
        that, below the 0.79 ρ0 of a flat surface row (decisions.md D5). The paper's 0.94
        belongs with the "farmani2019" scheme (set it with the scheme).
      mu: dynamic viscosity μ (Pa·s) of eqs. (2), (9).
      rho0: reference density of the fluid (kg/m³).
      g: gravitational acceleration (m/s², acting along −y).
      cfl: factor C of the adaptive time-step rule, Δt ≤ C · dr / v_max (`_stages.next_time_step`;
        the "farmani2019" scheme's eq. (10) keeps the paper's 0.1). Default 0.2 (decisions.md D6).
      h_over_dr: smoothing length ratio h/dr (paper: 1.2).
      eta_over_h: η/h of eqs. (8), (9) (paper: 0.1).
      surface_width: ε of the smooth free-surface indicator, as a fraction of ρ0 (used only when
        the scene asks for the smooth indicator; the hard rule (11) is ε → 0).
      source_relaxation: α of the "mixed" and "compression" PPE sources (weight of the
        density-invariant term per step).
      density_relaxation: τ/√(h/g) of the "relaxed" source (the flood scheme's): a density
        error decays over τ = density_relaxation · √(h/g), independent of Δt (decisions.md D2).
      u_ref: velocity floor (m/s) in eq. (10), guarding v_max = 0 at start; typically sqrt(g H).
      shift_coefficient: A of the particle shift δr = −A h |u| Δt ∇C (Skillen et al. 2013:
        A ≈ 1-6; decisions.md D4).
      gate_speed: lifting speed (m/s) of the scene's gate (`SceneConfig.gate`): it rises at
        this speed from t = 0 until it has risen its static `lift`, at t = lift / gate_speed.
        A case takes it from `geometry.gate.speed` (like u_ref from the depth, it is not a
        [physics] key); without a gate it does nothing (decisions.md D10).
      friction_coefficient: C_f of the quadratic wall friction τ = ρ C_f |u_t| u_t on every
        wall (bed, walls, obstacles, gate; `_stages.wall_shear`, decisions.md D11), traced
        only where `SceneConfig.wall_friction` is on (a case turns it on with C_f > 0).
        Default 0: the walls exert no shear beyond the viscous term.
    """

    beta: Array
    mu: Array
    rho0: Array
    g: Array
    cfl: Array
    h_over_dr: Array
    eta_over_h: Array
    surface_width: Array
    source_relaxation: Array
    u_ref: Array
    shift_coefficient: Array
    density_relaxation: Array
    gate_speed: Array
    friction_coefficient: Array

    @classmethod
    def create(
        cls,
        *,
        beta=0.7,
        mu=1.0e-3,
        rho0=1000.0,
        g=9.81,
        cfl=0.2,
        h_over_dr=1.2,
        eta_over_h=0.1,
        surface_width=0.01,
        source_relaxation=0.05,
        u_ref=1.0,
        shift_coefficient=2.0,
        density_relaxation=1.0,
        gate_speed=1.0,
        friction_coefficient=0.0,
        dtype=jnp.float64,
    ) -> "Params":
        """Build `Params` from floats with the paper's defaults (section 3 and 5)."""
        values = dict(
            beta=beta, mu=mu, rho0=rho0, g=g, cfl=cfl, h_over_dr=h_over_dr,
            eta_over_h=eta_over_h, surface_width=surface_width,
            source_relaxation=source_relaxation, u_ref=u_ref,
            shift_coefficient=shift_coefficient, density_relaxation=density_relaxation,
            gate_speed=gate_speed, friction_coefficient=friction_coefficient,
        )
        for name, v in values.items():
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise TypeError(f"Params.{name} must be a number, got {v!r}") from None
            if not jnp.isfinite(f):
                raise ValueError(f"Params.{name} must be finite, got {v!r}")
        _check_range("beta", beta, 0.0, 1.0)
        _check_positive("rho0", rho0)
        _check_positive("cfl", cfl)
        _check_positive("h_over_dr", h_over_dr)
        _check_positive("eta_over_h", eta_over_h)
        _check_positive("surface_width", surface_width)
        _check_positive("u_ref", u_ref)
        if float(shift_coefficient) < 0:
            raise ValueError(f"Params.shift_coefficient must be >= 0, got {shift_coefficient!r}")
        _check_positive("density_relaxation", density_relaxation)
        _check_positive("gate_speed", gate_speed)
        if float(friction_coefficient) < 0:
            raise ValueError(f"Params.friction_coefficient must be >= 0, got "
                             f"{friction_coefficient!r}")
        if float(mu) < 0:
            raise ValueError(f"Params.mu must be >= 0, got {mu!r}")
        if float(g) < 0:
            raise ValueError(f"Params.g must be >= 0 (gravity acts along -y), got {g!r}")
        return cls(**{k: jnp.asarray(v, dtype=dtype) for k, v in values.items()})

    def astype(self, dtype) -> "Params":
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=dtype), self)


def _check_positive(name, v):
    if not float(v) > 0:
        raise ValueError(f"Params.{name} must be > 0, got {v!r}")


def _check_range(name, v, lo, hi):
    if not lo < float(v) < hi:
        raise ValueError(f"Params.{name} must lie in ({lo}, {hi}), got {v!r}")


# -- batches of members (ensembles, several experiments) ------------------------------------
PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(Params))


def tree_stack(trees):
    """Stack pytrees of equal structure along a new leading (member) axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def stack_params(params: Sequence[Params], dtype=None) -> Params:
    """Stack a list of `Params` into one `Params` whose leaves have shape ``[B]``."""
    params = list(params)
    if not params:
        raise ValueError("stack_params needs at least one Params")
    for i, p in enumerate(params):
        if not isinstance(p, Params):
            raise TypeError(f"member {i} is a {type(p).__name__}, not jisph.Params")
        if any(np.ndim(getattr(p, f)) != 0 for f in PARAM_FIELDS):
            raise ValueError(f"member {i} is already batched; stack unbatched Params")
    dtype = dtype or params[0].beta.dtype
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x, dtype) for x in xs]),
                                  *params)


def unstack_params(batch: Params) -> list:
    """The inverse of `stack_params`: a list of unbatched `Params`."""
    n = batch_size(batch)
    return [jax.tree_util.tree_map(lambda a, i=i: a[i], batch) for i in range(n)]


def batch_size(batch: Params) -> int:
    shapes = {np.shape(getattr(batch, f)) for f in PARAM_FIELDS}
    if len(shapes) != 1 or len(next(iter(shapes))) != 1:
        raise ValueError(f"a Params batch has leaves of one shape [B]; got shapes {shapes}")
    return next(iter(shapes))[0]
