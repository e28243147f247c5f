"""No steps for finished episodes: the loop over steps stops once no rollout of the batch is
live, and the numbers are those of the full ``T_max``-step scan."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import em_stats
from mcem_jax.envs.base import Env
from mcem_jax.horizons import geometric_weights, sample_horizons
from mcem_jax.registry import get_env, get_policy
from mcem_jax.rollout import STOP_CHECK, evaluate, rollouts

SYN = get_env("synthetic")
SYN_POLICY = get_policy(SYN)


class FallParams(NamedTuple):
    limit: float = 0.5


def _fall_reset(key, params):
    x = 0.1 * jax.random.normal(key, (1,))
    return x, jnp.concatenate([x, jnp.ones(1)])


def _fall_step(x, action, key, params):
    x = x + 0.1 * (x + action) + 0.02 * jax.random.normal(key, (1,))
    done = jnp.abs(x[0]) > params.limit                      # "falls" when it leaves the band
    return x, jnp.concatenate([x, jnp.ones(1)]), jnp.exp(-x ** 2), done


FALL = Env(name="fall", reset=_fall_reset, step=_fall_step, params_type=FallParams, obs_size=2,
           action_size=1)


def _both(env, policy, theta, sigma, horizons, key, params, T_max, second_moment=False,
          **kw):
    b0, rho = geometric_weights(0.9, 0.99)
    run = lambda stop: jax.jit(lambda k: rollouts(
        env, policy, theta, sigma, horizons, jax.random.split(k, horizons.shape[0]), params,
        em_stats(env, policy, b0, rho, second_moment=second_moment), T_max=T_max,
        stop_early=stop, **kw)[0])(key)
    return run(True), run(False)


@pytest.mark.parametrize("rng_block, axis", [
    (0, "first"), pytest.param(7, "last", marks=pytest.mark.slow),
    pytest.param(0, "last", marks=pytest.mark.slow), pytest.param(7, "first", marks=pytest.mark.slow)])
def test_stopping_early_gives_the_full_scans_numbers(rng_block, axis):
    """Geometric horizons (most end well before T_max), blocks that do not divide T_max."""
    horizons = sample_horizons(jax.random.key(3), 64, 0.95, 100, "renormalise")
    assert int(horizons.max()) < 99                     # the batch ends before T_max
    early, full = _both(SYN, SYN_POLICY, jnp.array([-6.0, 2.0]), jnp.ones(2), horizons,
                        jax.random.key(0), SYN.make_params(noise=0.01), 100,
                        rng_block=rng_block, rollout_axis=axis, second_moment=True)
    for name in early._fields:
        np.testing.assert_array_equal(np.asarray(getattr(early, name)),
                                      np.asarray(getattr(full, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(early.steps), np.asarray(horizons) + 1)


@pytest.mark.slow
def test_episodes_that_end_by_done_stop_the_loop_with_the_same_numbers():
    policy = get_policy(FALL, "linear")
    horizons = jnp.full((32,), 199, jnp.int32)
    early, full = _both(FALL, policy, jnp.array([2.0, 0.0]), 0.3 * jnp.ones(2), horizons,
                        jax.random.key(1), FALL.make_params(), 200)
    for name in early._fields:
        np.testing.assert_array_equal(np.asarray(getattr(early, name)),
                                      np.asarray(getattr(full, name)), err_msg=name)
    assert int(early.steps.max()) < 100                 # every episode fell well before 200


def test_the_loop_computes_only_up_to_the_longest_live_rollout():
    """Count the environment steps the compiled loop computes (a host callback in the step):
    with every horizon 4 it runs one check interval, not T_max steps."""
    calls = []

    def step(x, action, key, params):
        jax.debug.callback(lambda: calls.append(1))
        return _fall_step(x, action, key, params)

    env = Env(name="counted", reset=_fall_reset, step=step, params_type=FallParams, obs_size=2,
              action_size=1)
    policy = get_policy(env, "linear")
    b0, rho = geometric_weights(0.9, 0.99)

    def computed(horizon, stop):
        calls.clear()
        jax.block_until_ready(rollouts(
            env, policy, jnp.zeros(2), jnp.zeros(2), jnp.full((4,), horizon, jnp.int32),
            jax.random.split(jax.random.key(0), 4), env.make_params(limit=1e9),
            em_stats(env, policy, b0, rho), T_max=200, stop_early=stop)[0])
        jax.effects_barrier()
        return len(calls)

    full = computed(199, False)
    assert full > 0 and computed(199, True) == full
    assert computed(4, True) * 200 == full * STOP_CHECK          # one interval of STOP_CHECK


@pytest.mark.slow
def test_evaluation_stops_when_every_episode_has_ended():
    policy = get_policy(FALL, "linear")
    v, stats = jax.jit(lambda k: evaluate(FALL, policy, jnp.array([3.0, 0.0]), k,
                                          FALL.make_params(), n=16, T=500))(jax.random.key(2))
    assert int(stats.steps.max()) < 100 and np.isfinite(float(v))
