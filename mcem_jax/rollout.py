"""Rollouts: ``m`` episodes as a ``vmap`` over a ``lax.scan`` of ``T_max`` steps.

Variable horizons are masks: step ``t`` of rollout ``i`` counts while
``t <= T_i`` and the episode has not ended (a step that reports ``done``
counts, the ones after it do not). Random numbers are keyed by
``fold_in(key, t)``, so the first steps of a rollout do not depend on
``T_max``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.envs.base import Env, as_reward_vector
from .policies import Policy
from .statistics import RolloutStats, accumulate, init_stats


class Trajectory(NamedTuple):
    """Per-step record of a rollout (only built when asked for; O(T_max) memory)."""

    obs: jax.Array      # (T_max, obs_size)  observation the action was taken from
    action: jax.Array   # (T_max, action_size)
    eps: jax.Array      # (T_max, d)
    reward: jax.Array   # (T_max, K)
    mask: jax.Array     # (T_max,)


def rollout(env: Env, policy: Policy, theta, sigma, horizon, key, env_params, b0, rho, *,
            T_max: int, per_episode: bool = False, explore: bool = True,
            trajectory: bool = False, second_moment: bool = False, rng_block: int = 0):
    """One rollout of horizon ``horizon`` (``horizon + 1`` steps) under ``theta + eps_t``.

    Returns ``(RolloutStats, Trajectory | None)``. ``b(t) = b0 * rho^t``.
    ``second_moment`` also accumulates ``num2 = sum_t Q_t eps_t^2``.

    Random numbers: with ``rng_block = 0`` step ``t`` derives its keys as
    ``split(fold_in(k, t))`` (five threefry hashes a step with ``d = 2``). With
    ``rng_block = B`` the steps run in blocks of ``B``: block ``j`` draws the exploration of
    its ``B`` steps and their ``B`` environment keys at once from ``fold_in(k, j)`` (three
    hashes a step), and an environment with ``noise`` (see :mod:`mcem_jax.envs.base`) has its
    ``B`` steps' noise drawn from those keys in the same batch; memory ``O(B)``, still flat in
    ``T_max``. Same distribution, another stream, so other numbers than ``rng_block = 0``.
    """
    d, K = policy.n_params, env.num_rewards
    k_reset, k_eps, k_steps = jax.random.split(key, 3)
    state, obs = env.reset(k_reset, env_params)
    dtype = jnp.result_type(theta)
    eps_episode = sigma * jax.random.normal(k_eps, (d,), dtype)

    def exploration(k_explore, shape=()):
        if not explore:
            return jnp.zeros(shape + (d,), dtype)
        if per_episode:
            return jnp.broadcast_to(eps_episode, shape + (d,))
        return sigma * jax.random.normal(k_explore, shape + (d,), dtype)

    def body(carry, t, drawn=None):
        state, obs, alive, cum_eps, cum_eps2, stats = carry
        if drawn is None:
            k_explore, k_env = jax.random.split(jax.random.fold_in(k_steps, t))
            eps = exploration(k_explore)
        else:
            eps, k_env = drawn          # a key, or with env.noise that key's draws
        action = policy.apply(theta + eps, obs)
        step = env.step_noise if drawn is not None and env.noise is not None else env.step
        state, next_obs, reward, done = step(state, action, k_env, env_params)
        reward = as_reward_vector(reward, K)
        mask = alive & (t <= horizon) & (t < T_max)      # blocks may pad past T_max
        cum_eps = cum_eps + eps
        cum_eps2 = cum_eps2 + eps * eps if second_moment else None
        b_t = b0 * rho ** t.astype(dtype)
        stats = accumulate(stats, t, reward, cum_eps, b_t, mask, policy.channel_of_param,
                           jnp.all(jnp.isfinite(next_obs)), cum_eps2,
                           env.step_score(state, reward, env_params))
        alive = alive & ~(mask & done)
        out = Trajectory(obs, action, eps, reward, mask) if trajectory else None
        return (state, next_obs, alive, cum_eps, cum_eps2, stats), out

    zeros = jnp.zeros((d,), dtype)
    carry = (state, obs, jnp.ones((), bool), zeros, zeros if second_moment else None,
             init_stats(d, K, dtype))
    # the step index rides in the carry (``xs=None``): an ``arange(T_max)`` of inputs would be
    # the one buffer that grows with the horizon
    def counted(step):
        def f(c, x):
            inner, t = c
            inner, out = step(inner, t) if x is None else step(inner, t, x)
            return (inner, t + 1), out
        return f

    t0 = jnp.zeros((), jnp.int32)
    if not rng_block:
        ((*_, stats), _), traj = jax.lax.scan(counted(body), (carry, t0), None, length=T_max)
        return stats, traj
    B = min(rng_block, T_max)
    n_blocks = -(-T_max // B)

    def block_keys(j):
        return tuple(jax.random.split(jax.random.fold_in(k_steps, j)))

    # block j's keys ride in the carry, computed at the end of block j - 1: a loop carry is
    # materialised, so XLA cannot fuse (and recompute) their derivation into every draw
    def block(c, _):
        (carry, (k_e, k_s)), j = c
        eps, noise = exploration(k_e, (B,)), jax.random.split(k_s, B)
        if env.noise is not None:       # the block's noise in one batch: no draw left in a step
            noise = jax.vmap(env.noise, (0, None))(noise, env_params)
        (carry, _), out = jax.lax.scan(counted(body), (carry, j * B), (eps, noise))
        return ((carry, block_keys(j + 1)), j + 1), out

    (((*_, stats), _), _), traj = jax.lax.scan(block, ((carry, block_keys(t0)), t0), None,
                                               length=n_blocks)
    if traj is not None:
        traj = jax.tree.map(lambda x: x.reshape((n_blocks * B,) + x.shape[2:])[:T_max], traj)
    return stats, traj


def rollouts(env, policy, theta, sigma, horizons, keys, env_params, b0, rho, **static):
    """``rollout`` vmapped over ``(horizons, keys)``: one batch of ``m`` episodes."""
    fn = lambda h, k: rollout(env, policy, theta, sigma, h, k, env_params, b0, rho, **static)
    return jax.vmap(fn)(horizons, keys)


def evaluate(env: Env, policy: Policy, theta, key, env_params, *, n: int, T: int):
    """Mean undiscounted score of ``n`` rollouts of ``T`` steps without exploration.

    The score is the environment's ``score`` (the reward channels summed when it has none).
    """
    keys = jax.random.split(key, n)
    horizons = jnp.full((n,), T - 1, jnp.int32)
    one = jnp.ones((), jnp.result_type(theta))
    stats, _ = rollouts(env, policy, theta, jnp.zeros_like(theta), horizons, keys, env_params,
                        one, one, T_max=T, explore=False)
    return jnp.mean(stats.score), stats
