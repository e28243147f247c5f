"""``rollout_axis``: the batch of rollouts first (``(m, n)`` arrays in a step) or last
(``(n, m)``) gives the rollouts of :func:`rollout` itself, whatever the environment, the
random-number blocks, the horizons or an early ``done``; only speed differs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import em_stats

from mcem_jax.core.policies import linear
from mcem_jax.core.rollout import rollout, rollouts
from mcem_jax.envs import Env
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.em import EMConfig, EMHParams, make_em

M, T = 6, 40


def run_all(env, policy, theta, second_moment=False, **static):
    keys = jax.random.split(jax.random.key(5), M)
    horizons = jnp.array([0, 3, 17, 25, 39, 39], jnp.int32)      # the last one is T_max - 1
    b0, rho = jnp.float32(1.0), jnp.float32(0.97)
    sigma = 0.2 * jnp.ones_like(theta)
    params = env.default_params()
    red = em_stats(env, policy, b0, rho, second_moment=second_moment)
    one = jax.jit(jax.vmap(lambda h, k: rollout(env, policy, theta, sigma, h, k, params, red,
                                                 T_max=T, **static)))(horizons, keys)
    out = {axis: jax.jit(lambda h, k: rollouts(env, policy, theta, sigma, h, k, params, red,
                                                T_max=T, rollout_axis=axis, **static))(horizons, keys)
           for axis in ("first", "last")}
    return one, out["first"], out["last"]


def assert_same(a, b, rtol):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and la
    for x, y in zip(la, lb):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=rtol,
                                   atol=rtol * max(1.0, float(np.max(np.abs(np.asarray(y, float))))))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["synthetic", "helicopter_channels", "robba"])
@pytest.mark.parametrize("block", [0, 16])
def test_both_layouts_give_the_single_rollouts(name, block):
    env = get_env(name)
    policy = get_policy(env)
    theta = jnp.asarray(policy.default_theta or np.full(policy.n_params, -1.0), jnp.float32)
    one, first, last = run_all(env, policy, theta, rng_block=block, trajectory=True,
                               second_moment=True)
    assert_same(first, one, 0.0)                 # the same program as vmap(rollout)
    assert_same(last, one, 1e-5)                 # another layout: float rounding at most
    assert first[1].obs.shape == (M, T, env.obs_size)
    steps, counted = np.asarray(last[0].steps), np.array([1, 4, 18, 26, 40, 40])
    assert np.all(steps <= counted) and (name != "synthetic" or np.all(steps == counted))


@pytest.mark.slow
def test_layouts_agree_on_episode_exploration_and_early_termination():
    # a 1-D walker that ends its episode once it passes 1: rollouts stop at different steps
    def reset(key, params):
        x = jnp.zeros((1,))
        return x, x

    def step(state, action, key, params):
        x = state + jnp.abs(action) + 0.1 * jax.random.uniform(key, (1,))
        return x, x, jnp.exp(-x), x[0] > 1.0

    env = Env("walker", reset, step, tuple, obs_size=1, action_size=1)
    policy = linear(1)
    one, first, last = run_all(env, policy, jnp.array([0.3]), per_episode=True, trajectory=True)
    assert_same(first, one, 0.0)
    assert_same(last, one, 1e-5)
    steps = np.asarray(last[0].steps)
    assert steps.min() < steps.max() <= T and steps[0] == 1     # stopped early, and differently


@pytest.mark.slow
def test_update_is_the_same_in_either_layout():
    env = get_env("synthetic")
    policy = get_policy(env)
    hp = EMHParams(0.95, 0.99, jnp.ones(2), env.make_params(noise=0.01))
    theta = {}
    for axis in ("first", "last"):
        alg = make_em(env, policy, EMConfig(rollouts=64, T_max=50, rollout_axis=axis))
        state = alg.init(jnp.array([-10.0, 3.0]))
        update = jax.jit(alg.update)
        for k in range(3):
            state, _ = update(state, jax.random.key(k), hp)
        theta[axis] = np.asarray(state.theta) - [-10.0, 3.0]        # the steps taken
    assert np.all(np.abs(theta["first"]) > 1e-2)
    np.testing.assert_allclose(theta["last"], theta["first"], rtol=1e-4)


def test_rollout_axis_is_validated():
    env = get_env("synthetic")
    with pytest.raises(ValueError, match="rollout_axis must be one of"):
        rollouts(env, get_policy(env), jnp.zeros(2), jnp.ones(2), jnp.zeros(2, jnp.int32),
                 jax.random.split(jax.random.key(0), 2), env.default_params(),
                 T_max=3, rollout_axis="middle")
