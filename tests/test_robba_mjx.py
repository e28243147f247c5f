"""The MJX robot (envs/robba_mjx.py) against the analytic one, and the engine running on it
through the brax adapter."""

import jax
import pytest
import jax.numpy as jnp
import numpy as np

from mcem_jax.envs.robba import DETUNE, RobBaParams, integrate, lqr_gains
from mcem_jax.envs.robba_mjx import robba_mjx_env, robot_state
from mcem_jax.evaluation import flights
from mcem_jax.registry import get_env, get_policy


@pytest.mark.slow
def test_open_loop_trajectories_agree_with_the_analytic_model():
    """From a tilt of 0.05 rad: 0.2 s at 0 V (it falls), then 0.2 s at +3 V (the wheels catch
    it). Tolerance: 0.01 rad of tilt and 2 mm of position over those 0.4 s (20 periods). The
    MJX wheel slips a little on its soft contact, which the analytic model does not."""
    env = robba_mjx_env()
    tilt0 = 0.05
    voltages = jnp.array([0.0] * 10 + [3.0] * 10, jnp.float32)

    @jax.jit
    def mjx_run(v):
        ps = env.pipeline_init(jnp.zeros(env.sys.nq).at[2].set(tilt0).at[3].set(-tilt0),
                               jnp.zeros(env.sys.nv))
        def body(ps, u):
            ps = env.pipeline_step(ps, u[None])
            return ps, robot_state(ps)
        return jax.lax.scan(body, ps, v)[1]

    @jax.jit
    def analytic_run(v):
        def body(q, u):
            q = integrate(q, u, RobBaParams())
            return q, q
        return jax.lax.scan(body, jnp.array([0.0, tilt0, 0.0, 0.0]), v)[1]

    a, b = np.asarray(mjx_run(voltages)), np.asarray(analytic_run(voltages))
    R = RobBaParams().R
    assert np.abs(a[:, 1] - b[:, 1]).max() < 0.01, np.abs(a[:, 1] - b[:, 1]).max()
    assert np.abs(R * (a[:, 0] - b[:, 0])).max() < 0.002
    assert b[9, 1] > 1.8 * tilt0 and b[-1, 1] < b[9, 1]       # it fell, then was caught


@pytest.mark.slow
def test_lqr_balances_the_mjx_robot_through_the_engine():
    env = get_env("robba_mjx")
    policy = get_policy(env)
    np.testing.assert_allclose(policy.default_theta, DETUNE * lqr_gains(), rtol=1e-6)
    fl = jax.jit(lambda th, k: flights(env, policy, th, k, env.params_type(), n=8, T=200))(
        jnp.asarray(lqr_gains(), jnp.float32), jax.random.key(3))
    summary = fl.summary()
    assert summary["crashes"] == 0, summary            # no fall, pulse included
    assert summary["mean"] > 250                       # of 400: balanced, little motion
