"""The NumPy RobBa of the benchmarks (scripts/reference/numpy_robba.py) is the engine's analytic model: the
same states, estimates and rewards step by step through the pulse and a fall."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts" / "reference"))
import numpy_robba as nr  # noqa: E402

from mcem_jax.envs.robba import SensorNoise  # noqa: E402
from mcem_jax.experiments.registry import get_env, get_policy  # noqa: E402

ENV = get_env("robba")
THETA = np.asarray(get_policy(ENV).default_theta)


def test_numpy_step_follows_the_engine_through_the_pulse_and_a_fall():
    m, T = 6, 60
    params = ENV.default_params()
    state, obs = jax.vmap(lambda k: ENV.reset(k, params))(jax.random.split(jax.random.key(1), m))
    # the same episodes in NumPy: the engine's start, as float64 rows
    s = dict(q=np.asarray(state.q, float).T, t=0, bias=np.asarray(state.bias, float),
             kick=np.asarray(state.kick, float), kf=np.asarray(state.kf, float).T,
             P=np.transpose(np.asarray(state.P, float), (1, 2, 0)),
             x_hat=np.asarray(state.x_hat, float), v_hat=np.asarray(state.v_hat, float),
             fallen=np.zeros(m, bool))
    np_obs = np.asarray(obs, float).T
    gains = THETA[:, None] * np.linspace(0.2, 1.0, m)        # the weakest gains let it fall
    step = jax.jit(jax.vmap(lambda st, a, z: ENV.step_noise(st, a, z, params)))
    rng = np.random.default_rng(0)
    for t in range(T):
        gz, az = rng.standard_normal(m), rng.standard_normal((2, m))
        action = np.sum(gains * np.asarray(obs, float).T, 0)
        state, obs, reward, done = step(state, jnp.asarray(action, jnp.float32)[:, None],
                                        SensorNoise(jnp.asarray(gz, jnp.float32),
                                                    jnp.asarray(az.T, jnp.float32)))
        s, np_obs, np_r = nr.step(s, action, gz, az)
        np.testing.assert_allclose(np.asarray(state.q, float).T, s["q"], rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(np.asarray(obs, float).T, np_obs, rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(np.asarray(reward[:, 0], float), np_r, rtol=1e-3, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(state.fallen), s["fallen"])
    assert s["fallen"].any() and not s["fallen"].all()


def test_numpy_and_python_iterations_are_the_same_update():
    sigma = np.abs(THETA) / 2
    a = nr.numpy_iteration(THETA, sigma, 4, 50, np.random.default_rng(3))
    assert np.all(np.isfinite(a)) and not np.allclose(a, THETA)
    b = nr.numpy_iteration(THETA, sigma, 1, 50, np.random.default_rng(4))
    c = nr.python_iteration(THETA, sigma, 1, 50, np.random.default_rng(4))
    np.testing.assert_allclose(b, c, rtol=1e-12)
