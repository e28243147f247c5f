"""MCEM (Vlassis et al. 2009) and PoWER (Kober & Peters 2008): one implementation.

One iteration from ``theta_k`` (SPEC §2.1):

1. draw ``T_i ~ a(T)`` and run ``m`` rollouts with exploration ``eps_it``;
2. ``Q_it = sum_{tau=t}^{T_i} b(tau) r_{i,tau}``;
3. ``theta_{k+1} = theta_k + [sum_i 1/(T_i+1) sum_t Q_it eps_it] / [sum_i 1/(T_i+1) sum_t Q_it]``.

PoWER is the case ``a(T) = 1{T = H-1}`` (``H`` steps) and constant ``b``
(SPEC §2.2); both are computed from streaming statistics
(:mod:`mcem_jax.statistics`), optionally on the best rollouts only
(:mod:`mcem_jax.accel.elite`). With ``K`` reward channels each parameter is
updated by the channel that drives it (``policy.channel_of_param``).

Static (shape-changing) configuration is :class:`EMConfig`; everything else
is traced data in :class:`EMHParams`, so a sweep over ``gamma``, ``delta``,
``sigma`` or an environment parameter is a ``vmap`` of the same compiled update.

Bad data never reaches ``theta``: rollouts with a non-finite reward or
observation are dropped from the M-step (``metrics['nonfinite_rollouts']``);
a negative reward among the counted steps (the EM update needs
non-negative rewards) leaves ``theta`` unchanged and sets
``metrics['negative_reward']``; so does a channel with no reward at all
(``metrics['no_reward']``, a 0/0 update). :func:`mcem_jax.train.train` turns
the first two into errors.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.envs.base import Env
from mcem_jax.accel.elite import elite_mask, scores
from mcem_jax.horizons import TRUNCATIONS, geometric_weights, sample_horizons, uniform_weights
from mcem_jax.policies import Policy
from mcem_jax.rollout import rollouts
from mcem_jax.statistics import RolloutStats

ALGORITHMS = ("mcem", "power")
EXPLORATIONS = ("step", "episode")


class EMConfig(NamedTuple):
    """Static configuration: changing any field recompiles."""

    algo: str = "mcem"              # "mcem" | "power"
    rollouts: int = 50              # m
    T_max: int = 100                # MCEM: longest rollout (steps); PoWER: H (steps)
    elite: int = 0                  # best-k rollouts per channel in the M-step (0: all)
    exploration: str = "step"       # "step": eps drawn every step; "episode": once per rollout
    truncation: str = "renormalise"  # how a(T) is cut at T_max (see horizons.py)
    horizon: str | None = None      # override: "geometric" (MCEM) | "fixed" (PoWER)
    weights: str | None = None      # override: "geometric" (MCEM) | "uniform" (PoWER)
    elite_rule: str | None = None   # override: "per_step" (MCEM) | "return" (PoWER)

    def resolved(self) -> "EMConfig":
        mcem = self.algo == "mcem"
        return self._replace(
            horizon=self.horizon or ("geometric" if mcem else "fixed"),
            weights=self.weights or ("geometric" if mcem else "uniform"),
            elite_rule=self.elite_rule or ("per_step" if mcem else "return"))


class EMHParams(NamedTuple):
    """Traced hyperparameters (a pytree): sweep them with ``vmap``."""

    gamma: Any       # reward-weight discount, 0 < gamma < delta
    delta: Any       # horizon-prior parameter, delta <= 1
    sigma: Any       # (d,) exploration standard deviations
    env: Any         # the environment's params pytree


class EMState(NamedTuple):
    theta: jax.Array
    iteration: jax.Array


class Algorithm(NamedTuple):
    init: Any
    update: Any
    config: EMConfig


def check_config(cfg: EMConfig) -> None:
    def bad(msg):
        raise ValueError(msg)
    if cfg.algo not in ALGORITHMS:
        bad(f"algo.name must be one of {ALGORITHMS}, got {cfg.algo!r}")
    if cfg.rollouts < 1:
        bad(f"algo.rollouts must be >= 1, got {cfg.rollouts}")
    if cfg.T_max < 1:
        bad(f"algo.T_max must be >= 1, got {cfg.T_max}")
    if not 0 <= cfg.elite <= cfg.rollouts:
        bad(f"algo.elite = {cfg.elite} must be between 0 and algo.rollouts = {cfg.rollouts}")
    if cfg.exploration not in EXPLORATIONS:
        bad(f"algo.exploration must be one of {EXPLORATIONS}, got {cfg.exploration!r}")
    if cfg.truncation not in TRUNCATIONS:
        bad(f"algo.truncation must be one of {TRUNCATIONS}, got {cfg.truncation!r}")
    r = cfg.resolved()
    if r.horizon not in ("geometric", "fixed"):
        bad(f"algo.horizon must be 'geometric' or 'fixed', got {r.horizon!r}")
    if r.weights not in ("geometric", "uniform"):
        bad(f"algo.weights must be 'geometric' or 'uniform', got {r.weights!r}")
    if r.elite_rule not in ("per_step", "return"):
        bad(f"algo.elite_rule must be 'per_step' or 'return', got {r.elite_rule!r}")


def m_step(theta, stats: RolloutStats, horizons, *, elite: int, elite_rule: str,
           channel_of_param):
    """The M-step on per-rollout statistics: ``theta + sum_i w_i num_i / sum_i w_i den_i``.

    ``w_i = 1/(T_i + 1)`` times the elite mask. Returns ``(theta_new, info)``.
    """
    ch = jnp.asarray(channel_of_param)
    finite = (stats.finite & jnp.all(jnp.isfinite(stats.num), -1)
              & jnp.all(jnp.isfinite(stats.den), -1))
    s = scores(stats.ret, horizons, finite, elite_rule)
    mask = elite_mask(s, elite) * finite[:, None]
    w = mask / (horizons + 1).astype(theta.dtype)[:, None]            # (m, K)
    num = jnp.where(finite[:, None], stats.num, 0.0)                  # (m, d)
    den = jnp.where(finite[:, None], stats.den, 0.0)                  # (m, K)
    num_total = jnp.sum(w[:, ch] * num, axis=0)                       # (d,)
    den_total = jnp.sum(w * den, axis=0)                              # (K,)
    den_j = den_total[ch]
    negative = jnp.any(finite & (stats.min_reward < 0))
    ok = (den_j > 0) & ~negative
    step = jnp.where(ok, num_total / jnp.where(ok, den_j, 1.0), 0.0)
    info = dict(
        negative_reward=negative,
        no_reward=jnp.any(den_total <= 0),
        nonfinite_rollouts=jnp.sum(~finite),
        step_norm=jnp.linalg.norm(step),
    )
    return theta + step, info


def make_em(env: Env, policy: Policy, config: EMConfig = EMConfig()) -> Algorithm:
    """``init(theta0) -> state`` and ``update(state, key, hparams) -> (state, metrics)``.

    ``update`` is a pure function (jit, vmap or shard it as you like); the
    rollouts, E-step, selection and M-step all happen inside it.
    """
    check_config(config)
    if policy.num_channels != env.num_rewards:
        raise ValueError(f"policy '{policy.name}' has {policy.num_channels} reward channel(s), "
                         f"environment '{env.name}' gives {env.num_rewards}")
    cfg = config.resolved()
    m, T_max = cfg.rollouts, cfg.T_max

    def init(theta0) -> EMState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        if theta.shape != (policy.n_params,):
            raise ValueError(f"theta0 must have shape ({policy.n_params},), got {theta.shape}")
        return EMState(theta, jnp.zeros((), jnp.int32))

    def update(state: EMState, key, hp: EMHParams):
        k_h, k_r = jax.random.split(key)
        if cfg.horizon == "fixed":
            horizons = jnp.full((m,), T_max - 1, jnp.int32)
        else:
            horizons = sample_horizons(k_h, m, hp.delta, T_max, cfg.truncation)
        if cfg.weights == "uniform":
            b0, rho = uniform_weights(T_max)
        else:
            b0, rho = geometric_weights(hp.gamma, hp.delta)
        dtype = state.theta.dtype
        sigma = jnp.broadcast_to(jnp.asarray(hp.sigma, dtype), state.theta.shape)
        stats, _ = rollouts(env, policy, state.theta, sigma, horizons, jax.random.split(k_r, m),
                            hp.env, jnp.asarray(b0, dtype), jnp.asarray(rho, dtype),
                            T_max=T_max, per_episode=cfg.exploration == "episode")
        theta, info = m_step(state.theta, stats, horizons, elite=cfg.elite,
                             elite_rule=cfg.elite_rule, channel_of_param=policy.channel_of_param)
        good = stats.finite
        explore_return = (jnp.sum(jnp.where(good, jnp.sum(stats.ret, -1), 0.0))
                          / jnp.maximum(jnp.sum(good), 1))
        metrics = dict(info, explore_return=explore_return, rollouts=jnp.asarray(m, jnp.int32),
                       env_steps=jnp.sum(stats.steps), mean_horizon=jnp.mean(horizons + 1.0))
        return EMState(theta, state.iteration + 1), metrics

    return Algorithm(init, update, config)
