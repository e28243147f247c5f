"""Blocked random numbers (``algo.rng_block``): the same rollouts where no randomness is drawn
per step, the same distribution where it is, padding past ``T_max`` masked."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import em_stats

from mcem_jax.core.rollout import rollout
from mcem_jax.envs import scale_rewards
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.em import EMConfig, EMHParams, make_em

ENV = get_env("synthetic")
POLICY = get_policy(ENV)


def update(block, params, exploration="episode", m=16, key=0):
    alg = make_em(ENV, POLICY, EMConfig(rollouts=m, T_max=30, exploration=exploration,
                                        rng_block=block))
    hp = EMHParams(0.95, 0.99, jnp.ones(2), params)
    return jax.jit(alg.update)(alg.init(jnp.array([-10.0, 3.0])), jax.random.key(key), hp)


@pytest.mark.slow
def test_without_per_step_randomness_blocks_change_nothing():
    # no dynamics noise and exploration once per rollout: no random number is drawn per step,
    # so blocks of 8 (padded from 30 to 32 steps) must give the per-step rollouts exactly
    quiet = ENV.make_params(noise=0.0, start_noise=0.0)
    a, ma = update(0, quiet)
    b, mb = update(8, quiet)
    np.testing.assert_allclose(np.asarray(a.theta), np.asarray(b.theta), rtol=1e-6)
    assert int(ma["env_steps"]) == int(mb["env_steps"])
    noisy = ENV.make_params(noise=0.01)
    c, _ = update(8, noisy, exploration="step")
    d, _ = update(0, noisy, exploration="step")
    assert not np.allclose(np.asarray(c.theta), np.asarray(d.theta))     # another stream


def test_blocked_trajectory_is_cut_to_t_max_and_masked():
    stats, traj = rollout(ENV, POLICY, jnp.array([-10.0, 3.0]), jnp.ones(2), jnp.int32(29),
                          jax.random.key(1), ENV.make_params(), T_max=30,
                          trajectory=True, rng_block=8)
    assert traj.obs.shape == (30, 2) and traj.eps.shape == (30, 2)
    assert int(stats.steps) == 30 and int(traj.mask.sum()) == 30
    assert np.all(np.asarray(traj.eps).std(0) > 0.5)                   # eps drawn, sigma = 1


def test_blocked_random_numbers_have_the_per_step_distribution():
    params = ENV.make_params(noise=0.01)
    keys = jax.random.split(jax.random.key(3), 4000)

    def returns(block):
        fn = lambda k: rollout(ENV, POLICY, jnp.array([-10.0, 3.0]), jnp.ones(2), jnp.int32(59), k,
                               params, T_max=60, rng_block=block)[0].ret[0]
        return np.asarray(jax.jit(jax.vmap(fn))(keys))

    a, b = returns(0), returns(20)
    se = np.sqrt(a.var() / len(a) + b.var() / len(b))
    assert abs(a.mean() - b.mean()) < 4 * se, (a.mean(), b.mean(), se)
    assert 0.8 < b.std() / a.std() < 1.25


def test_rng_block_is_validated():
    with pytest.raises(ConfigError, match="rng_block must be >= 0"):
        load_runs({"env": {"name": "synthetic"}, "algo": {"rng_block": -1}})


# --- environments that split a step into a draw and a transition (Env.noise / step_noise) ------

NOISY_ENVS = ["synthetic", "helicopter", "helicopter_channels", "helicopter_expcost", "robba"]


@pytest.mark.slow
@pytest.mark.parametrize("name", NOISY_ENVS)
def test_step_is_its_noise_then_step_noise(name):
    env = get_env(name)
    params = env.default_params()
    state, _ = env.reset(jax.random.key(4), params)
    action = 0.3 * jnp.ones((env.action_size,))
    for i in range(3):
        key = jax.random.key(10 + i)
        a = env.step(state, action, key, params)
        b = env.step_noise(state, action, env.noise(key, params), params)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        state = a[0]


def _quiet_step_env():
    """The synthetic problem whose ``step`` cannot be traced: only ``step_noise`` may run."""
    def step(*_):
        raise AssertionError("a blocked rollout called env.step")
    return dataclasses.replace(ENV, name="synthetic-noise-only", step=step)


def test_blocked_rollout_takes_the_noise_from_the_batch_draw_not_the_step():
    params = ENV.make_params(noise=0.05)
    theta = jnp.array([-10.0, 3.0])

    def run(env, block):
        return rollout(env, POLICY, theta, 0.3 * jnp.ones(2), jnp.int32(39), jax.random.key(2),
                       params, em_stats(ENV, POLICY, 0.05, 0.95), T_max=40, trajectory=True,
                       rng_block=block)

    stats, traj = run(_quiet_step_env(), 8)
    with pytest.raises(AssertionError, match="called env.step"):
        run(_quiet_step_env(), 0)
    # the same keys, drawn per step inside the loop by an environment without ``noise``:
    # the same numbers
    plain = dataclasses.replace(ENV, noise=None, step_noise=None)
    stats_p, traj_p = run(plain, 8)
    np.testing.assert_allclose(np.asarray(traj.obs), np.asarray(traj_p.obs), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(stats.num), np.asarray(stats_p.num), rtol=1e-4)
    assert np.asarray(traj.obs).std() > 0


def test_noise_and_step_noise_come_together_and_scale_rewards_keeps_both():
    with pytest.raises(ValueError, match="both noise and step_noise"):
        dataclasses.replace(ENV, step_noise=None)
    scaled = scale_rewards(ENV, 3.0)
    params = ENV.make_params()
    state, _ = ENV.reset(jax.random.key(0), params)
    z = ENV.noise(jax.random.key(1), params)
    r = ENV.step_noise(state, jnp.zeros(1), z, params)[2]
    r3 = scaled.step_noise(state, jnp.zeros(1), z, params)[2]
    np.testing.assert_allclose(np.asarray(r3), 3.0 * np.asarray(r), rtol=1e-6)
