"""Gradients of every calibratable `Params` field through one long rollout (issue 31).

Issue 31 asks each `Params` field worth calibrating to agree with a central difference to 1e-4
relative (float64) through a rollout of at least 500 steps. One twin experiment checks them all
with one reverse pass: the density relaxation τ of the flood source (decisions.md D2), the
shifting strength A (D4), the viscosity μ, the wall friction's C_f (D11, the stage traced) and
the gate's lifting speed (D10), on `tests/data/gate.toml` (a gate lifted at 0.5 m/s off a
0.1 m reservoir onto a 2 cm tailwater) over 501 fixed steps of 0.6 ms, with the rollout's √N
checkpointing (reverse mode through the scan and the CG adjoint). The loss holds levels every
2 dr and a pressure sensor on the bed downstream of the gate, read as its piezometric level
(D21), so the sensor's reading is differentiated through the same adjoint.

The loss is piecewise smooth in these parameters: the shift's cap, the wall guard's choice of
the wall normal, a particle's free-surface class, the gate sweeping particles into and out of
wall supports, CG stopping after another number of iterations. Central differences with a
relative step of 1e-5 straddle such switches here (off by 137× in τ, 33× in A, 58× in C_f,
4.8 % in the gate speed; measured with the default CG tolerance), so each parameter uses the
two relative steps of `STEPS`, and the test checks that the two agree with each other before it
compares them with the gradient. Measured on this rollout with `cg_rtol` 1e-9: the pairs agree
with each other to 0.3-4e-6 and with reverse mode to 0.2-11e-6; with the default `cg_rtol`
(1e-6) the converged differences are 1.6e-5 (gate speed) to 8.4e-5 (τ) off reverse mode, the
adjoint solved to the forward solve's tolerance.

This one test replaces three (the gate speed over 501 steps, τ/A/μ/C_f over a 512-step column
collapse, μ through a wall sensor): one compiled rollout and one reverse pass instead of three.
"""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest

from jisph import _calibrate as C
from jisph._cases import load_case

GATE = pathlib.Path(__file__).parent / "data" / "gate.toml"
X0, DR = 0.1, 0.01  # the gate's upstream face and the spacing of tests/data/gate.toml
KW = {"dt_max": 6e-4, "cg_rtol": 1e-9}
T_OBS = (0.1, 0.2, 0.3)  # the gate stops at lift / speed = 0.3 s (truth), 0.273 s (start)
SENSOR = (0.25, 0.5 * DR)  # on the bed, 0.15 m downstream of the gate: the released bore passes
# the truth: the defaults, C_f = 0.004 and the gate at 0.5 m/s; the start:
AT = dict(density_relaxation=1.5, shift_coefficient=3.0, mu=2e-3, friction_coefficient=0.006,
          gate_speed=0.55)
STEPS = dict(density_relaxation=(1e-6, 1e-7), shift_coefficient=(1e-6, 1e-7), mu=(1e-5, 1e-6),
             friction_coefficient=(1e-6, 1e-7), gate_speed=(1e-7, 1e-8))


@pytest.fixture(scope="module")
def twin():
    case = load_case(GATE, **{"geometry.gate": {"x": X0, "height": 0.15, "speed": 0.5,
                                                 "lift": 0.15},
                              "physics.friction_coefficient": 0.004})
    scene = case.build()
    assert scene.config.wall_friction and scene.config.shifting
    stations = np.arange(0.5 * DR, 0.5, 2 * DR)
    n = len(T_OBS)
    t = np.concatenate([np.repeat(T_OBS, len(stations)), T_OBS])
    x = np.concatenate([np.tile(stations, n), np.full(n, SENSOR[0])])
    y = np.concatenate([np.full(n * len(stations), np.nan), np.full(n, SENSOR[1])])
    measure = C.Rollout(scene, t, x, y_obs=y, params=scene.params, **KW)
    level_obs, info = measure.run(scene.params)
    assert int(info.code) == 0
    start = scene.params.replace(**{k: jnp.asarray(v) for k, v in AT.items()})
    obj = C.Objective(scene, dict(t=t, x=x, level=level_obs, y=y), start,
                      parameters=tuple(AT), checkpoint="sqrt", rollout_kwargs=KW)

    def loss(**values):
        lv, info = measure.run(start.replace(**{k: jnp.asarray(v) for k, v in values.items()}))
        assert int(info.code) == 0
        return float(np.mean((lv - level_obs) ** 2))

    return obj, loss, measure, level_obs, np.isfinite(y)


def test_every_parameter_matches_central_differences_over_500_steps(twin):
    obj, loss, measure, level_obs, sensor = twin
    assert measure.n_steps >= 500
    # the sensor is wet at every observation (the tailwater, then the bore)
    assert np.all(level_obs[sensor] - SENSOR[1] > 0.5 * DR)
    value, grad, levels, info = obj.evaluate()
    assert int(info.code) == 0
    assert value == pytest.approx(loss(), rel=1e-10)  # the objective is this loss
    assert value > 0  # the start is off the truth: a twin misfit, not a zero residual
    # the sensor's share of the misfit is not negligible, so its path is in the check
    share = np.sum((levels - level_obs)[sensor] ** 2) / np.sum((levels - level_obs) ** 2)
    print({"sensor share of the loss": share})
    assert share > 0.01
    for name, v in AT.items():
        fd = [(loss(**{name: v * (1 + h)}) - loss(**{name: v * (1 - h)})) / (2 * h * v)
              for h in STEPS[name]]
        print(name, {"reverse": grad[name], "differences": dict(zip(STEPS[name], fd))})
        assert abs(grad[name]) > 0
        assert fd[0] == pytest.approx(fd[1], rel=2e-5), name  # the differences converged
        assert grad[name] == pytest.approx(fd[0], rel=1e-4), name
