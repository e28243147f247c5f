"""The NumPy helicopter of the benchmarks (scripts/reference/numpy_helicopter.py) is the engine's: the same
states, observations and reward channels step by step, and an iteration that learns alike."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts" / "reference"))
import numpy_helicopter as nh  # noqa: E402

from mcem_jax.core.policies import HELICOPTER_BASELINE, helicopter_blocks  # noqa: E402
from mcem_jax.experiments.registry import get_env  # noqa: E402

ENV = get_env("helicopter_channels")
POLICY = helicopter_blocks(True)


def test_numpy_step_follows_the_engine_for_a_flight():
    m, T = 5, 40
    rng = np.random.default_rng(0)
    params = ENV.make_params(wind_north=1.5, wind_east=-0.5)
    theta = np.asarray(HELICOPTER_BASELINE)[:, None] + 0.05 * rng.standard_normal((12, m))
    state, obs = jax.vmap(lambda k: ENV.reset(k, params))(jax.random.split(jax.random.key(0), m))
    s = nh.start(m)
    step = jax.jit(jax.vmap(lambda st, a, g: ENV.step_noise(st, a, g, params)))
    act = jax.vmap(POLICY.apply, (1, 0))
    for _ in range(T):
        gusts = rng.standard_normal((6, m))
        state, obs, reward, done = step(state, act(jnp.asarray(theta, jnp.float32), obs),
                                        jnp.asarray(gusts.T, jnp.float32))
        s = nh.step(s, nh.policy(theta, nh.observe(s)), gusts, (1.5, -0.5))
        np_obs = nh.observe(s)
        for name in ("vel", "pos", "rate", "quat", "noise"):
            np.testing.assert_allclose(np.asarray(getattr(state, name)).T, s[name], rtol=2e-3,
                                       atol=2e-5, err_msg=name)
        np.testing.assert_allclose(np.asarray(obs).T, np_obs, rtol=2e-3, atol=2e-5)
        np.testing.assert_allclose(np.asarray(reward).T, nh.channel_rewards(s, np_obs),
                                   rtol=2e-3, atol=2e-5)
        np.testing.assert_array_equal(np.asarray(state.crashed), s["crashed"])
    assert np.abs(s["pos"]).max() > 1e-3                      # it moved


def test_numpy_crash_is_sticky_and_zeroes_the_rewards():
    s = nh.start(2)
    s["vel"][0, 1] = 4.99                                     # rollout 1 about to exceed 5 m/s
    s = nh.step(s, np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, -1.0]]), np.zeros((6, 2)))
    assert s["crashed"].tolist() == [False, True]
    assert np.all(nh.channel_rewards(s, nh.observe(s))[:, 1] == 0)
    assert nh.channel_rewards(s, nh.observe(s))[:, 0].sum() > 0


def test_numpy_and_python_iterations_are_the_same_update():
    sigma = 0.1 * np.abs(HELICOPTER_BASELINE) + 0.002
    a = nh.numpy_iteration(HELICOPTER_BASELINE, sigma, 3, 30, np.random.default_rng(1))
    assert np.all(np.isfinite(a)) and not np.allclose(a, HELICOPTER_BASELINE)
    # the loop draws rollout by rollout, so compare the statistics of the same rollouts: one
    b = nh.numpy_iteration(HELICOPTER_BASELINE, sigma, 1, 30, np.random.default_rng(2))
    c = nh.python_iteration(HELICOPTER_BASELINE, sigma, 1, 30, np.random.default_rng(2))
    np.testing.assert_allclose(b, c, rtol=1e-12)
