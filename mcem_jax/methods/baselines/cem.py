"""The cross-entropy method over policy parameters (Rubinstein & Kroese 2004).

The search distribution is ``N(mu, diag s^2)``, ``mu`` the state's ``theta``. Each iteration
draws ``K`` candidates ``theta_k = mu + s * z_k`` (``algo.rollouts``), flies each once for ``H``
steps without exploration, and refits to the best ``k`` (``algo.elite``; 0: 10% of ``K``):

    mu <- (1 - alpha) mu + alpha mean(elite),
    s^2 <- (1 - alpha) s^2 + alpha var(elite) + noise^2,

``alpha`` (``algo.cem_alpha``) and ``noise`` (``algo.cem_noise``, keeps ``s`` from collapsing)
traced. ``s`` starts at ``algo.sigma``. This is the black-box method whose "keep the best
rollouts" the thesis's best-rollout selection borrows; it needs no gradient and no learning
rate, and any sign of reward.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.base import (Algorithm, BuildContext, Method, Metrics, Option, Plan, check_range,
                                param_vector, positive_int, register_method, validated)
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.methods.accel.elite import resolve_elite, selection_options
from mcem_jax.methods.baselines.black_box import Proposal, make_black_box, per_parameter


class CEMConfig(NamedTuple):
    algo: str = "cem"
    rollouts: int = 50              # K candidates per iteration
    T_max: int = 100                # H: steps per rollout
    elite: int = 0                  # k best (0: ceil(K / 10))


def check_cem_hparams(hp) -> None:
    check_range("algo.sigma", hp.sigma, 0, lo_open=True)
    check_range("algo.cem_alpha", hp.alpha, 0, 1, lo_open=True)
    check_range("algo.cem_noise", hp.noise, 0)


@validated(check_cem_hparams)
class CEMHParams(NamedTuple):
    sigma: Any                      # initial std of the search distribution, per parameter
    env: Any
    alpha: Any = 1.0                # smoothing of the refit
    noise: Any = 0.0                # extra std added to s each refit


class CEMState(NamedTuple):
    theta: jax.Array                # mu
    iteration: jax.Array
    std: jax.Array                  # s (NaN until the first update: then sigma)


def elite_count(config: CEMConfig) -> int:
    return config.elite or max(1, math.ceil(config.rollouts / 10))


def check_cem_config(config: CEMConfig) -> None:
    if config.rollouts < 1 or config.T_max < 1:
        raise ValueError(f"algo.rollouts and algo.H must be >= 1, got {config.rollouts}, "
                         f"{config.T_max}")
    if not 1 <= elite_count(config) <= config.rollouts:
        raise ValueError(f"algo.elite = {config.elite} must be between 0 and algo.rollouts = "
                         f"{config.rollouts}")


def refit(mu, s, cands, R, good, k: int, alpha, noise):
    """The refit to the best ``k`` usable candidates (``R``: returns, ``good``: usable):
    ``(new mu, new s, candidates best first)``; ``mu, s`` unchanged with fewer than ``k``.

    The spread is the elites' around *their* mean (``var(elite)``). evosax's SimpleES with
    the same elites, uniform weights and ``c_std = 1`` measures it around the *old* mean, so
    its ``s^2`` is larger by ``(new mu - mu)^2`` (tests/test_evosax.py checks both)."""
    order = jnp.argsort(jnp.where(good, -R, jnp.inf))
    elite = cands[order[:k]]
    alpha = jnp.asarray(alpha, mu.dtype)
    new_mu = (1 - alpha) * mu + alpha * jnp.mean(elite, 0)
    new_s = jnp.sqrt((1 - alpha) * s ** 2 + alpha * jnp.var(elite, 0)
                     + jnp.asarray(noise, mu.dtype) ** 2)
    ok = jnp.sum(good) >= k
    return jnp.where(ok, new_mu, mu), jnp.where(ok, new_s, s), order


def make_cem(env: Env, policy: Policy, config: CEMConfig = CEMConfig()) -> Algorithm:
    check_cem_config(config)
    K, H, k = config.rollouts, config.T_max, elite_count(config)

    def init(theta0) -> CEMState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        return CEMState(theta, jnp.zeros((), jnp.int32), jnp.full_like(theta, jnp.nan))

    def start(state: CEMState, hp: CEMHParams):
        """``s``: ``algo.sigma`` before the first refit."""
        return jnp.where(jnp.isnan(state.std), per_parameter(hp.sigma, state.theta), state.std)

    def propose(state: CEMState, key, hp: CEMHParams) -> Proposal:
        """The ``K`` candidates ``mu + s z_k``."""
        mu = state.theta
        k_cand, k_env = jax.random.split(key)
        eps = start(state, hp) * jax.random.normal(k_cand, (K,) + mu.shape, mu.dtype)
        return Proposal(eps, mu + eps, jax.random.split(k_env, K))

    def refit_(state: CEMState, plan: Plan, aux, got, hp: CEMHParams):
        mu, R, good = state.theta, got.ret, got.good
        cands = plan.theta + plan.eps[:, 0]
        new_mu, new_s, order = refit(mu, start(state, hp), cands, R, good, k, hp.alpha,
                                     hp.noise)
        metrics = Metrics.of_candidates(
            got, new_mu, mu, new_s,
            dict(elite_return=jnp.mean(R[order[:k]]), usable_rollouts=jnp.sum(good)))
        return CEMState(new_mu, state.iteration + 1, new_s), metrics

    return make_black_box(env, policy, config, H, init, propose, refit_)


def _build_cem(v: dict, ctx: BuildContext):
    config = CEMConfig(rollouts=v["rollouts"], T_max=v["H"], elite=resolve_elite(v))
    hparams = CEMHParams(sigma=param_vector("algo.sigma", v["sigma"], ctx.n_params),
                         env=ctx.env_params, alpha=v["cem_alpha"], noise=v["cem_noise"])
    return config, hparams


CEM = register_method(Method(
    name="cem", scenarios="candidates", config_type=CEMConfig, hparams_type=CEMHParams,
    options={"rollouts": Option("int", 50, "K candidates per iteration",
                                check=positive_int("algo.rollouts")),
             "H": Option("int", 100, "steps per rollout (default: the episode length)",
                          check=positive_int("algo.H"), env_default="episode_length"),
             "sigma": Option("floats", 1.0, "initial std of the search distribution"),
             **selection_options(),
             "cem_alpha": Option("float", 1.0, "smoothing of the refit (traced)"),
             "cem_noise": Option("float", 0.0, "std added at each refit (traced)")},
    build=_build_cem, make=make_cem, steps=lambda c: c.rollouts * c.T_max,
    doc="the cross-entropy method over policy parameters (Rubinstein & Kroese 2004)"))
