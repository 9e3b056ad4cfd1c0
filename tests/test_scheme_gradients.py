"""Gradients of the default scheme's own calibratable parameters through a long rollout.

Issue 31 asks each `Params` field worth calibrating to agree with a central difference to 1e-4
relative (float64) through a rollout of at least 500 steps. Here: the density relaxation τ of
the "relaxed" source (decisions.md D2), the shifting strength A (D4), the viscosity μ and the
wall friction's C_f (D11, the stage traced), on one column collapse over 512 fixed steps with
the rollout's √N checkpointing (reverse mode through the scan and the CG adjoint): one reverse
pass gives all four.

The loss is piecewise smooth in τ, A and C_f: the shift's cap, the wall guard's choice of the
wall normal and the bed guard switch at isolated parameter values, so central differences with
a relative step of 1e-4 or 1e-5 can straddle a switch (measured before C_f was traced here: τ
1.4e-5 at 1e-4 against −9.76e-7 at 1e-5; C_f 6.9 % off at 1e-4). Each parameter's differences
use the two relative steps of `STEPS`, and the test checks that the two agree with each other
before it compares them with the gradient. Measured on this rollout: τ (1e-6, 1e-7) agree to
1.3e-5 and with reverse mode to 4.2e-6; A at 1e-6 is 3.0e-5 off reverse mode and 2.8e-5 off
1e-7 (a switch near), while 1e-7 and 1e-8 agree to 1.1e-5 and with reverse mode to 1.9e-6; μ,
whose loss has no such switch, agrees to 2.1e-5 at 1e-5 (at 1e-7, δμ = 2e-10 Pa·s, its
difference is rounding); C_f (1e-6, 1e-7) agree with reverse mode to 1.1e-5.
"""


import jax.numpy as jnp
import numpy as np
import pytest

import jisph
from jisph import _calibrate as C

A, DR = 0.05, 0.05 / 6
DT = 0.075 * DR  # fixed step, below the adaptive rule's bounds in this collapse
T_OBS = (0.1, 0.2, 0.32)
STEPS = dict(density_relaxation=(1e-6, 1e-7), shift_coefficient=(1e-7, 1e-8), mu=(1e-5, 1e-6),
             friction_coefficient=(1e-6, 1e-7))
# the start; the truth: the defaults and C_f = 0.004
AT = dict(density_relaxation=1.5, shift_coefficient=3.0, mu=2e-3, friction_coefficient=0.006)
CF_TRUE = 0.004


@pytest.fixture(scope="module")
def twin():
    scene = jisph.column_collapse(a=A, dr=DR, tank_length=4 * A, wall_friction=True)
    truth = scene.params.replace(friction_coefficient=jnp.asarray(CF_TRUE))
    stations = np.arange(0.5 * DR, 4 * A, 2 * DR)
    t_obs = np.repeat(np.asarray(T_OBS), len(stations))
    x_obs = np.tile(stations, len(T_OBS))
    measure = C.Rollout(scene, t_obs, x_obs, params=truth, dt_max=DT)
    level_obs, _ = measure.run(truth)
    start = truth.replace(**{k: jnp.asarray(v) for k, v in AT.items()})
    obj = C.Objective(scene, (t_obs, x_obs, level_obs), start, parameters=tuple(AT),
                      checkpoint="sqrt", rollout_kwargs={"dt_max": DT})

    def loss(**values):
        lv, info = measure.run(start.replace(**{k: jnp.asarray(v) for k, v in values.items()}))
        assert int(info.code) == 0
        return float(np.mean((lv - level_obs) ** 2))

    return obj, loss, measure


def test_scheme_parameters_match_central_differences_over_500_steps(twin):
    obj, loss, measure = twin
    assert measure.n_steps >= 500
    value, grad, _, info = obj.evaluate()
    assert int(info.code) == 0
    assert value == pytest.approx(loss(), rel=1e-10)  # the objective is this loss
    assert value > 0  # the start is off the truth: a twin misfit, not a zero residual
    for name, v in AT.items():
        fd = [(loss(**{name: v * (1 + h)}) - loss(**{name: v * (1 - h)})) / (2 * h * v)
              for h in STEPS[name]]
        print(name, {"reverse": grad[name], "differences": dict(zip(STEPS[name], fd))})
        assert abs(grad[name]) > 0
        assert fd[0] == pytest.approx(fd[1], rel=2e-5), name  # the differences converged
        assert grad[name] == pytest.approx(fd[0], rel=1e-4), name
