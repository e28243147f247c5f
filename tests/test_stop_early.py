"""No steps for finished episodes: the loop over steps stops once no rollout of the batch is
live, and the numbers are those of the full ``T_max``-step scan."""

import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import em_stats

from mcem_jax.core.horizons import geometric_weights, sample_horizons
from mcem_jax.core.rollout import STOP_CHECK, evaluate, rollouts
from mcem_jax.envs.base import Env
from mcem_jax.experiments.registry import get_env, get_policy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import hlo_kernels  # noqa: E402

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


# --- a narrowed batch (rollouts(..., narrow=True), algo.narrow) ---------------------------------

def stopping_loops(f) -> int:
    """The loops at the top of ``f``'s program that stop on a condition (threefry's rounds are
    loops too, of a known trip count)."""
    return sum(lp.depth == 0 and lp.trip_count is None
               for lp in hlo_kernels.loops(f.lower().compile().as_text()))


def _narrowed(env, policy, theta, sigma, horizons, params, T_max, **kw):
    b0, rho = geometric_weights(0.9, 0.99)
    keys = jax.random.split(jax.random.key(4), horizons.shape[0])
    red = em_stats(env, policy, b0, rho, second_moment=True)
    run = lambda narrow: jax.jit(lambda: rollouts(
        env, policy, theta, sigma, horizons, keys, params, red, T_max=T_max, narrow=narrow,
        **kw)[0])
    return run(True), run(False)


@pytest.mark.parametrize("rng_block, axis", [(50, "first"), (0, "last"), (16, "last")])
def test_a_narrowed_batch_gives_the_whole_batchs_numbers(rng_block, axis):
    """Geometric horizons over 20 blocks: most rollouts end early, the last 8 go on alone."""
    horizons = sample_horizons(jax.random.key(3), 50, 0.99, 1000, "renormalise")
    live_late = int(jnp.sum(horizons >= 200))
    assert 0 < live_late <= 8                    # at block 4 (step 200) at most 8 are live
    with_, without = _narrowed(SYN, SYN_POLICY, jnp.array([-6.0, 2.0]), jnp.ones(2), horizons,
                               SYN.make_params(noise=0.01), 1000, rng_block=rng_block,
                               rollout_axis=axis)
    a, b = with_(), without()
    for name in b._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                      err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.steps), np.asarray(horizons) + 1)
    # the narrowed program has the second loop over blocks (the narrow batch's), the other one
    assert (stopping_loops(with_), stopping_loops(without)) == (2, 1)


def test_episodes_that_end_by_done_narrow_the_batch_too():
    """Every horizon is T_max: the batch narrows because episodes fall (``done``)."""
    policy = get_policy(FALL, "linear")
    horizons = jnp.full((32,), 299, jnp.int32)
    with_, without = _narrowed(FALL, policy, jnp.array([2.0, 0.0]), 0.3 * jnp.ones(2), horizons,
                               FALL.make_params(), 300, rng_block=25)
    a, b = with_(), without()
    for name in b._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, name), float),
                                   np.asarray(getattr(b, name), float), rtol=1e-6, atol=1e-6,
                                   err_msg=name)
    assert int(b.steps.max()) < 100                      # every episode fell early


def test_a_short_or_small_batch_is_not_narrowed():
    """Fewer than 3 blocks, or fewer than 16 rollouts: one loop (nothing to save)."""
    for m, T_max in ((50, 100), (12, 1000)):
        horizons = jnp.full((m,), T_max - 1, jnp.int32)
        with_, _ = _narrowed(SYN, SYN_POLICY, jnp.zeros(2), jnp.ones(2), horizons,
                             SYN.make_params(), T_max, rng_block=50)
        assert stopping_loops(with_) == 1


def test_algo_narrow_is_off_by_default_and_reaches_the_update():
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.methods.em import EMConfig, make_em
    assert EMConfig().narrow is False
    out = []
    for value in ("false", "true"):
        run = load_runs("configs/synthetic.toml", [f"algo.narrow={value}", "algo.T_max=1000",
                                                   "algo.rollouts=32"])[0]
        assert run.config.narrow is (value == "true")
        alg = make_em(run.env, run.policy, run.config)
        state = alg.init(jnp.asarray([-8.8, 2.8], jnp.float32))
        hp = jax.tree.map(jnp.asarray, run.hparams)
        out.append(jax.jit(alg.update)(state, jax.random.key(7), hp))
    for x, y in zip(jax.tree.leaves(out[0]), jax.tree.leaves(out[1])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
