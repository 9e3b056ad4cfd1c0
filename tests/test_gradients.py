"""Reverse-mode gradients through 50 scanned steps of the default scheme (smooth surface rule,
CG by implicit differentiation via custom_linear_solve) against central finite differences in
float64."""

import jax
import jax.numpy as jnp
import pytest

import jisph
from jisph import Simulation
from jisph._driver import make_chunk


@pytest.fixture(scope="module")
def rollout():
    # a fixed Δt (dt_max below every bound of the adaptive rule), as the calibration rollouts
    # run: the rule's Δt is not differentiated (`_stages.next_time_step`), so with it adaptive
    # a central difference would also see the step sizes move with β (measured: −0.0149
    # against the gradient's −0.0182 at the adaptive Δt)
    u_ref = (9.81 * 0.1) ** 0.5
    scene = jisph.column_collapse(a=0.05, dr=0.01, tank_length=0.2,
                                  dt_max=0.5 * 0.2 * 0.01 / u_ref)
    sim = Simulation.from_scene(scene, chunk_steps=8)
    sim.advance(0.02)  # a moving free surface first
    # β = 0.94: the paper's value, where rule (11) flags the surface rows and their neighbours
    # cross its ramp (at the flood scheme's 0.7 nothing in this collapse is near the threshold
    # and dL/dβ is exactly 0, by AD and by differences alike)
    st0, nb0, p0 = sim.state, sim.nbrs, sim.params.replace(beta=jnp.asarray(0.94))
    chunk = make_chunk(jisph.make_step(scene.config, scene.spec, sim.pair_capacity), 50)

    def loss(beta, mu):
        st, _, code, _ = chunk(st0, nb0, p0.replace(beta=beta, mu=mu), jnp.asarray(1.0))
        fl = st.kind == int(jisph.Kind.FLUID)
        return jnp.sum(jnp.where(fl, st.position[:, 0] ** 2 + st.position[:, 1], 0.0)), code

    return loss, p0


def test_gradients_match_central_differences(rollout):
    loss, p0 = rollout
    both = jax.jit(loss)  # one compiled forward run for the value and the result code

    def value(b, m):
        v, code = both(b, m)
        assert int(code) == 0  # a clean rollout
        return v

    g_beta, g_mu = jax.jit(jax.grad(lambda b, m: loss(b, m)[0], argnums=(0, 1)))(p0.beta, p0.mu)
    fd_beta = (value(p0.beta + 1e-5, p0.mu) - value(p0.beta - 1e-5, p0.mu)) / 2e-5
    fd_mu = (value(p0.beta, p0.mu + 1e-6) - value(p0.beta, p0.mu - 1e-6)) / 2e-6
    assert abs(float(g_beta)) > 1e-4  # the smooth indicator makes β matter
    assert float(g_beta) == pytest.approx(float(fd_beta), rel=1e-3)
    assert float(g_mu) == pytest.approx(float(fd_mu), rel=1e-3)
