"""The same code on a GPU (issue 7), checked on the CPU: the compiled time loop has no host
round-trips (no callbacks, no infeed/outfeed, no host transfers), a float32 scene computes
in float32 throughout (not one float64 value in its compiled chunk), and both run under
JAX's strict dtype promotion (no implicit mixing of precisions anywhere in the step).

What runs between chunks on the host (progress, frames, the overflow check) is outside the
compiled loop by design (`Simulation.advance`)."""

import re

import jax
import jax.numpy as jnp
import pytest

import jisph
from jisph import Simulation
from jisph._driver import make_chunk

HOST = re.compile(r"callback|infeed|outfeed|send|recv|host", re.IGNORECASE)


def _lowered_chunk(dtype, **config):
    scene = jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2, dtype=dtype, **config)
    sim = Simulation.from_scene(scene, chunk_steps=8)
    step = jisph.make_step(scene.config, scene.spec, sim.pair_capacity)
    chunk = jax.jit(make_chunk(step, 8))
    tgt = jnp.asarray(0.01, scene.config.jdtype)
    return scene, sim, chunk, chunk.lower(sim.state, sim.nbrs, sim.params, tgt), tgt


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_time_loop_has_no_host_round_trips(dtype):
    _, _, _, lowered, _ = _lowered_chunk(dtype)
    text = lowered.as_text()
    calls = set(re.findall(r'custom_call @?"?([\w.]+)', text))
    print(sorted(calls))
    assert not [c for c in calls if HOST.search(c)], calls
    assert not HOST.search(" ".join(re.findall(r"stablehlo\.\w+", text)))
    assert "stablehlo.while" in text  # the scan and the CG loop stay on the device


def test_float32_chunk_has_no_float64_values():
    """In the compiled chunk (what runs) no value is float64. The lowered module still has
    float64 *scalar constants* converted to float32 (Python literals such as the 1.0 of
    ``jnp.where(mask, x, 1.0)``); XLA folds them, and nothing else may be float64."""
    _, _, _, lowered, _ = _lowered_chunk("float32")
    text = lowered.as_text()
    assert "f32" in text
    assert not re.findall(r"tensor<[\dx]+xf64>", text)  # no float64 array in the program
    assert set(re.findall(r"stablehlo\.(\w+)[^\n]*f64", text)) <= {"constant", "convert"}
    hlo = lowered.compile().as_text()
    assert "f32[" in hlo
    assert not re.findall(r"\bf64\[", hlo), [ln for ln in hlo.splitlines() if "f64[" in ln][:5]


OPTIONS = {
    "defaults": {},
    "every option": dict(laplacian="projection", projection_stabilisation=0.05,
                         free_surface="hard", wall_unknowns="density", shifting=True,
                         clamp_negative_pressure=True, source="mixed",
                         dummy_pressure="copy", wall_source="full"),
}


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("options", list(OPTIONS))
def test_step_runs_under_strict_dtype_promotion(dtype, options):
    # the scene and its neighbour list are host set-up; the step is traced and run under
    # the strict rule (jax-md's own code runs under the standard rule: `_neighbors`)
    scene, sim, _, _, tgt = _lowered_chunk(dtype, **OPTIONS[options])
    _strict_chunk(scene, sim, tgt, dtype)


def test_open_channel_step_runs_under_strict_dtype_promotion():
    scene = jisph.load_case("ozmen_cagatay_2014", dr=0.05, dtype="float32").build()
    sim = Simulation.from_scene(scene, chunk_steps=8)
    _strict_chunk(scene, sim, jnp.asarray(0.01, jnp.float32), "float32")


def _strict_chunk(scene, sim, tgt, dtype):
    step = jisph.make_step(scene.config, scene.spec, sim.pair_capacity)
    with jax.numpy_dtype_promotion("strict"):
        chunk = jax.jit(make_chunk(step, 8))
        state, _, code, info = chunk(sim.state, sim.nbrs, sim.params, tgt)
    assert int(code) == 0, jisph.describe(int(code))
    assert state.position.dtype == jnp.dtype(dtype)
    assert info.cg_residual.dtype == jnp.dtype(dtype)
