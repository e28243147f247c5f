"""MCEM with a(T) = 1{T=H-1}, b = 1/H is PoWER; the streaming E-step equals the double sum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import direct_update, flown, power_update

from mcem_jax.core.horizons import geometric_weights
from mcem_jax.core.statistics import accumulate, init_stats
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.em import EMConfig, EMHParams, m_step, make_em


def streaming_stats(eps, rewards, horizons, b0, rho, channel_of_param=None):
    """Run the package's accumulator over stored arrays (what the rollout scan does).

    rewards (m, T) for one channel, or (m, T, K) with ``channel_of_param`` naming each
    parameter's channel.
    """
    m, T, d = eps.shape
    if rewards.ndim == 2:
        rewards = rewards[..., None]
    K = rewards.shape[-1]
    channel_of_param = channel_of_param or (0,) * d

    def one(e, r, h):
        def body(carry, t):
            stats, cum = carry
            cum = cum + e[t]
            stats = accumulate(stats, t, r[t], cum, b0 * rho ** t, t <= h, channel_of_param)
            return (stats, cum), None
        (stats, _), _ = jax.lax.scan(body, (init_stats(d, K, e.dtype), jnp.zeros(d, e.dtype)),
                                     jnp.arange(T))
        return stats

    return jax.vmap(one)(eps, rewards, horizons)


@pytest.fixture
def random_data():
    rng = np.random.default_rng(0)
    m, T, d = 7, 12, 3
    return (rng.normal(size=(m, T, d)), rng.uniform(0, 2, size=(m, T)),
            rng.integers(0, T, size=m), rng.normal(size=d))


def test_streaming_equals_double_sum(random_data):
    eps, rewards, horizons, theta = random_data
    with jax.enable_x64(True):
        b0, rho = geometric_weights(0.9, 0.99)
        stats = streaming_stats(jnp.asarray(eps), jnp.asarray(rewards), jnp.asarray(horizons), b0, rho)
        got, _ = m_step(jnp.asarray(theta), stats, jnp.asarray(horizons), elite=0,
                        elite_rule="per_step", channel_of_param=(0, 0, 0))
        b = np.asarray(b0 * rho ** np.arange(eps.shape[1]))
        want = direct_update(theta, eps, rewards, horizons, b)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12, atol=1e-12)
        # and the elite subset agrees with the double sum over that subset
        got_e, _ = m_step(jnp.asarray(theta), stats, jnp.asarray(horizons), elite=3,
                          elite_rule="per_step", channel_of_param=(0, 0, 0))
        score = np.array([rewards[i, :h + 1].sum() / (h + 1) for i, h in enumerate(horizons)])
        keep = np.zeros(len(score), bool)
        keep[np.argsort(-score)[:3]] = True
        np.testing.assert_allclose(np.asarray(got_e), direct_update(theta, eps, rewards, horizons, b, keep),
                                   rtol=1e-12, atol=1e-12)


def test_mcem_with_fixed_horizon_and_constant_b_is_power_random_data(random_data):
    eps, rewards, _, theta = random_data
    m, H, d = eps.shape
    with jax.enable_x64(True):
        horizons = jnp.full((m,), H - 1)
        stats = streaming_stats(jnp.asarray(eps), jnp.asarray(rewards), horizons, 1.0 / (1 + H), 1.0)
        got, _ = m_step(jnp.asarray(theta), stats, horizons, elite=0, elite_rule="return",
                        channel_of_param=(0,) * d)
        np.testing.assert_allclose(np.asarray(got), power_update(theta, eps, rewards), rtol=1e-12)


@pytest.mark.parametrize("exploration", ["step", "episode"])
def test_mcem_with_fixed_horizon_and_constant_b_is_power_real_rollouts(exploration):
    env = get_env("synthetic")
    policy = get_policy(env)
    m, H = 20, 30
    with jax.enable_x64(True):
        theta = jnp.array([-3.0, 2.0])
        hp = EMHParams(0.95, 0.99, jnp.array([1.0, 1.0]), env.make_params(noise=0.01))
        key = jax.random.key(3)
        # MCEM's code path with a(T) = 1{T = H-1} and constant b(t)
        cfg = EMConfig(algo="mcem", rollouts=m, T_max=H, horizon="fixed", weights="uniform",
                       exploration=exploration)
        alg = make_em(env, policy, cfg)
        new, _ = jax.jit(alg.update)(alg.init(theta), key, hp)
        # the same rollouts, recorded step by step, and PoWER's update computed directly
        _, k_r = jax.random.split(key)
        _, traj = flown(env, policy, theta, hp.sigma, jnp.full((m,), H - 1),
                        jax.random.split(k_r, m), hp.env, T_max=H,
                        per_episode=exploration == "episode", rng_block=cfg.resolved().rng_block,
                        trajectory=True)
        want = power_update(theta, traj.eps, traj.reward[..., 0])
        assert np.all(np.asarray(traj.mask))
        np.testing.assert_allclose(np.asarray(new.theta), want, rtol=1e-10)
        # and the "power" preset is that same update
        power = make_em(env, policy, EMConfig(algo="power", rollouts=m, T_max=H, exploration=exploration))
        new_p, _ = jax.jit(power.update)(power.init(theta), key, hp)
        np.testing.assert_allclose(np.asarray(new_p.theta), want, rtol=1e-10)
        assert not np.allclose(np.asarray(new_p.theta), np.asarray(theta))


def test_reward_channels_update_their_own_parameter_blocks():
    """K channels from the same rollouts = K independent updates, elite chosen per channel."""
    rng = np.random.default_rng(1)
    m, T, channel_of_param = 9, 10, (0, 0, 1, 1, 1)
    d = len(channel_of_param)
    eps, rewards = rng.normal(size=(m, T, d)), rng.uniform(0, 2, size=(m, T, 2))
    horizons, theta = rng.integers(0, T, size=m), rng.normal(size=d)
    with jax.enable_x64(True):
        b0, rho = geometric_weights(0.9, 0.99)
        stats = streaming_stats(jnp.asarray(eps), jnp.asarray(rewards), jnp.asarray(horizons),
                                b0, rho, channel_of_param)
        got, _ = m_step(jnp.asarray(theta), stats, jnp.asarray(horizons), elite=4,
                        elite_rule="per_step", channel_of_param=channel_of_param)
    b = np.asarray(b0 * rho ** np.arange(T))
    for k, block in ((0, slice(0, 2)), (1, slice(2, 5))):
        score = np.array([rewards[i, :h + 1, k].sum() / (h + 1) for i, h in enumerate(horizons)])
        keep = np.zeros(m, bool)
        keep[np.argsort(-score)[:4]] = True
        want = direct_update(theta[block], eps[..., block], rewards[..., k], horizons, b, keep)
        np.testing.assert_allclose(np.asarray(got)[block], want, rtol=1e-12)
