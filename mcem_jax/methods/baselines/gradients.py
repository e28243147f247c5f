"""Likelihood-ratio policy gradients on the engine's rollouts: REINFORCE, G(PO)MDP and eNAC.

Exploration is in parameter space, as for MCEM: step ``t`` acts with ``theta + eps_t``,
``eps_t ~ N(0, diag sigma^2)`` drawn every step (``exploration = "step"``) or once per rollout
(``"episode"``). The policy's randomness is the exploration, ``theta_t = theta + eps_t ~
N(theta, sigma^2)``, so the score of a step is

    grad_theta log N(theta_t; theta, sigma^2) = eps_t / sigma^2 =: g_t,

and of a rollout ``psi = sum_t g_t`` (per episode: ``eps / sigma^2``, once). With ``R_i`` the
undiscounted return of rollout ``i`` over ``H`` steps and ``< >`` the mean over rollouts:

* REINFORCE (thesis eq 1.19), optimal constant baseline per parameter:
  ``g = <psi (R - b)>``, ``b_j = <psi_j^2 R> / <psi_j^2>``;
* G(PO)MDP (eq 1.20), time-dependent baselines: with ``G_t = sum_{k<=t} g_k``,
  ``g = < sum_t G_t (r_t - b_t) >``, ``b_tj = <G_tj^2 r_t> / <G_tj^2>``;
* episodic Natural Actor-Critic (eqs 1.21-1.23): least squares of ``R_i`` on ``[psi_i, 1]``,
  ``[w; J] = (X^T X)^-1 X^T Y``; ``w`` is the natural gradient ``F^-1 grad J``
  (``F = Cov(psi)``, the Fisher information of the exploration).

With shared scenarios (``env.randomize.scenarios = K``; docs/design.md, "Shared scenarios") the
``m`` rollouts are ``K`` groups, rollout ``i`` on scenario ``i mod K``, and each return is judged
within its model: REINFORCE's ``R_i`` and G(PO)MDP's ``r_it`` less the mean of the other
rollouts of the group (leave-one-out, so the estimate stays unbiased: it does not depend on
rollout ``i``'s exploration), eNAC's regression with an intercept per group instead of one.
``algo.cvar = eps`` keeps the groups of the worst ``ceil(eps K)`` scenarios (by their mean
return), or without scenarios the worst ``ceil(eps m)`` rollouts (EPOpt's sorting rule).

The step is an optax rule (:mod:`~mcem_jax.methods.baselines.optim`) with a traced learning rate.
Unlike EM, nothing here needs non-negative rewards. With several reward channels, ``r_t`` is
their sum.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core import scenarios
from mcem_jax.core.base import (Algorithm, BuildContext, Method, Metrics, Option, Plan, Results,
                                check_range, param_vector, positive_int, register_method, validated)
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.core.randomize import models
from mcem_jax.core.rollout import exploration, rollouts
from mcem_jax.core.statistics import returns_from_steps
from mcem_jax.methods.baselines.optim import OPTIMIZERS, ascend, make_optimizer

METHODS = ("reinforce", "gpomdp", "enac")


class PGConfig(NamedTuple):
    """Static configuration of a gradient method (changing a field recompiles)."""

    algo: str = "reinforce"         # "reinforce" | "gpomdp" | "enac" | "fd"
    rollouts: int = 50              # m (fd: perturbations)
    T_max: int = 100                # H: steps per rollout
    exploration: str = "step"       # "step" | "episode"
    optimizer: str = "sgd"          # "sgd" | "adam"


def check_pg_hparams(hp) -> None:
    """``lr > 0``, ``sigma > 0``, ``lr_decay > 0``, ``max_norm > 0`` (``inf``: no clipping)."""
    check_range("algo.lr", hp.lr, 0, lo_open=True)
    check_range("algo.sigma", hp.sigma, 0, lo_open=True)
    check_range("algo.lr_decay", hp.lr_decay, 0, lo_open=True)
    check_range("algo.max_grad_norm", hp.max_norm, 0, lo_open=True, allow_inf=True)


@validated(check_pg_hparams)
class PGHParams(NamedTuple):
    """Traced hyperparameters: a learning-rate sweep is a vmap over ``lr``. Concrete values are
    checked when built (``ValueError`` naming the field)."""

    lr: Any
    sigma: Any                      # exploration std (fd: perturbation size), per parameter
    env: Any
    lr_decay: Any = 1.0             # lr_k = lr * lr_decay^k
    max_norm: Any = jnp.inf         # gradient clipping by global norm (inf: none)


class PGState(NamedTuple):
    theta: jax.Array
    iteration: jax.Array
    opt_state: Any


def check_pg_config(cfg: PGConfig) -> None:
    if cfg.rollouts < 2:
        raise ValueError(f"algo.rollouts must be >= 2 for a gradient estimate, got {cfg.rollouts}")
    if cfg.T_max < 1:
        raise ValueError(f"algo.H must be >= 1, got {cfg.T_max}")
    if cfg.exploration not in ("step", "episode"):
        raise ValueError(f"algo.exploration must be 'step' or 'episode', got {cfg.exploration!r}")
    if cfg.optimizer not in OPTIMIZERS:
        raise ValueError(f"algo.optimizer must be one of {OPTIMIZERS}, got {cfg.optimizer!r}")


def others_mean(x, w, group, K: int):
    """Per element, the ``w``-weighted mean of ``x`` over the other rollouts of its group
    (leave-one-out; ``x`` and ``w`` ``(m, ...)``, ``group`` ``(m,)`` in ``[0, K)``); ``x``
    itself where the group has no other usable rollout, so its relative value is 0."""
    one_hot = jax.nn.one_hot(group, K, dtype=x.dtype)                          # (m, K)
    total = jnp.tensordot(one_hot, jnp.tensordot(one_hot.T, w * x, 1), 1) - w * x
    count = jnp.tensordot(one_hot, jnp.tensordot(one_hot.T, w, 1), 1) - w
    return jnp.where(count > 0, total / jnp.maximum(count, 1e-30), x)


def estimate(method: str, eps, live, rewards, good, sigma, per_episode: bool, group=None,
             K: int = 0):
    """The ascent direction of ``method`` from one batch (see the module docstring).

    ``eps`` ``(m, H, d)``, ``live``/``rewards`` ``(m, H)``, ``good`` ``(m,)``; ``group``
    ``(m,)`` each rollout's scenario of ``K`` (``None``: no shared scenarios).
    Returns ``(direction, info)``."""
    w = good.astype(eps.dtype)
    n = jnp.maximum(jnp.sum(w), 1.0)
    mean = lambda x: jnp.sum(w.reshape((-1,) + (1,) * (x.ndim - 1)) * x, 0) / n
    g = eps / sigma ** 2 * live[..., None]                             # (m, H, d) step scores
    psi = g[:, 0] if per_episode else jnp.sum(g, 1)                    # (m, d)
    R = jnp.sum(rewards, 1)                                            # (m,)
    if group is not None and method == "reinforce":  # each return judged within its model
        R = R - others_mean(R, w, group, K)
    if group is not None and method == "gpomdp":     # ... each step's reward, among the live
        lw = live * w[:, None]
        rewards = jnp.where(live > 0, rewards - others_mean(rewards, lw, group, K), 0.0)
    if method == "reinforce":
        b = mean(psi ** 2 * R[:, None]) / jnp.maximum(mean(psi ** 2), 1e-30)
        return mean(psi * (R[:, None] - b)), dict(baseline=jnp.mean(b))
    if method == "gpomdp":
        G = jnp.broadcast_to(g[:, :1], g.shape) if per_episode else jnp.cumsum(g, 1)
        G = G * live[..., None]
        b = mean(G ** 2 * rewards[..., None]) / jnp.maximum(mean(G ** 2), 1e-30)   # (H, d)
        return mean(jnp.sum(G * (rewards[..., None] - b), 1)), dict(baseline=jnp.mean(b))
    if method == "enac":                             # an intercept per group, or one
        ones = (jnp.ones_like(R)[:, None] if group is None
                else jax.nn.one_hot(group, K, dtype=R.dtype))
        X = jnp.concatenate([psi, ones], 1) * w[:, None]
        sol, *_ = jnp.linalg.lstsq(X, R * w)
        d = psi.shape[1]
        return sol[:d], dict(baseline=jnp.mean(sol[d:]))
    raise ValueError(f"unknown gradient method {method!r}; known: {METHODS}")


def make_pg(env: Env, policy: Policy, config: PGConfig = PGConfig()) -> Algorithm:
    """REINFORCE, G(PO)MDP or eNAC as ``init(theta0)`` / ``update(state, key, hparams)``."""
    check_pg_config(config)
    if config.algo not in METHODS:
        raise ValueError(f"make_pg: algo must be one of {METHODS}, got {config.algo!r}")
    m, H = config.rollouts, config.T_max
    per_episode = config.exploration == "episode"
    opt, init = make_optimizer(config.optimizer), pg_init(config)
    sigma_of = lambda state, hp: jnp.broadcast_to(jnp.asarray(hp.sigma, state.theta.dtype),
                                                  state.theta.shape)

    def worlds(key, hp):
        """Rollout ``i``'s shared scenario key, ``i mod K`` of the iteration's ``K`` (``None``
        without ``env.randomize.scenarios``)."""
        if not scenarios.count(hp.env):
            return None
        return scenarios.cycled(scenarios.keys(key, hp.env), m)

    def ask(state: PGState, key, hp: PGHParams) -> Plan:
        """The ``m`` exploring rollouts of ``H`` steps the update flies (:class:`Plan`)."""
        keys = jax.random.split(key, m)
        eps = exploration(keys, sigma_of(state, hp), T_max=H, per_episode=per_episode)
        shared, K = worlds(key, hp), scenarios.count(hp.env)
        return Plan(iteration=state.iteration, theta=state.theta,
                    horizons=jnp.full((m,), H - 1, jnp.int32), eps=eps, keys=keys, steps=H,
                    key=key, models=models(keys if shared is None else shared, hp.env),
                    scenario=None if shared is None else scenarios.groups(m, K),
                    scenario_keys=shared)

    def tell(state: PGState, plan: Plan, results: Results, hp: PGHParams):
        """The gradient step from the rewards the plan's rollouts earned."""
        got = returns_from_steps(results, plan.horizons)
        eps = jnp.broadcast_to(plan.eps, (m, H, plan.eps.shape[-1]))
        K = scenarios.count(hp.env)
        group = scenarios.groups(m, K) if K else None
        good, extra = got.good, {}
        if scenarios.has_cvar(hp.env):             # EPOpt: the worst scenarios only
            good = scenarios.worst_groups(got.ret, group, K, got.good,
                                          scenarios.cvar_level(hp.env, got.ret.dtype))
            extra = dict(cvar_rollouts=jnp.sum(good))
        direction, info = estimate(config.algo, eps, got.live.astype(eps.dtype), got.rewards,
                                   good, sigma_of(state, hp), per_episode, group, K)
        return finish(opt, state, direction, hp, got.ret, got.good, dict(info, **extra), m,
                      jnp.sum(got.steps))

    def update(state: PGState, key, hp: PGHParams):
        """``tell(ask(...))`` on the plan's rollouts flown here (with their trajectories:
        O(m H d) memory)."""
        plan = ask(state, key, hp)
        shared = {} if plan.scenario_keys is None else {"scenario": plan.scenario_keys}
        stats, traj = rollouts(env, policy, state.theta, sigma_of(state, hp), plan.horizons,
                               plan.keys, hp.env, T_max=H, per_episode=per_episode,
                               trajectory=True, **shared)
        return tell(state, plan, Results(traj.reward, traj.mask, ~stats.finite), hp)

    return Algorithm(init, update, config, ask=ask, tell=tell)


def pg_init(config: PGConfig):
    """``init(theta0) -> PGState`` with the optimiser's state for ``theta0``."""
    opt = make_optimizer(config.optimizer)

    def init(theta0) -> PGState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        return PGState(theta, jnp.zeros((), jnp.int32), opt.init(theta))

    return init


def finish(opt, state: PGState, direction, hp, ret, good, info, rollouts_used, env_steps):
    """The optax step and the metrics every method reports (the training loop reads them);
    ``ret`` ``(m,)`` the rollouts' returns, ``good`` the usable ones."""
    lr = hp.lr * jnp.asarray(hp.lr_decay, state.theta.dtype) ** state.iteration
    direction = jnp.where(jnp.all(jnp.isfinite(direction)), direction, 0.0)
    theta, opt_state = ascend(opt, state.opt_state, state.theta, direction, lr, hp.max_norm)
    sigma = jnp.mean(jnp.broadcast_to(jnp.asarray(hp.sigma, theta.dtype), theta.shape))
    metrics = Metrics(
        explore_return=jnp.sum(jnp.where(good, ret, 0.0)) / jnp.maximum(jnp.sum(good), 1),
        rollouts=jnp.asarray(rollouts_used, jnp.int32),
        env_steps=env_steps,
        step_norm=jnp.linalg.norm(theta - state.theta), sigma=sigma,
        negative_reward=jnp.zeros((), bool), no_reward=jnp.zeros((), bool),
        nonfinite_rollouts=jnp.sum(~good),
        extra=dict(info, grad_norm=jnp.linalg.norm(direction), lr=lr))
    return PGState(theta, state.iteration + 1, opt_state), metrics


# ---------------------------------------------------------------------------------------------
# The gradient methods as configs see them (mcem_jax.core.base.Method)

def pg_options(lr: float) -> dict[str, Option]:
    """The ``[algo]`` keys of a gradient method, its learning-rate default ``lr``."""
    return {
        "rollouts": Option("int", 50, "rollouts per gradient estimate (fd: perturbations)",
                           check=positive_int("algo.rollouts", 2)),
        "H": Option("int", 100, "steps per rollout (default: the episode length)",
                          check=positive_int("algo.H"), env_default="episode_length"),
        "sigma": Option("floats", 1.0, "exploration std per parameter (fd: perturbation size)"),
        "exploration": Option("str", "step", "eps drawn every step, or once per rollout",
                              choices=("step", "episode")),
        "optimizer": Option("str", "sgd", "the optax step rule", choices=OPTIMIZERS),
        "lr": Option("float", lr, "learning rate (traced)"),
        "lr_decay": Option("float", 1.0, "lr_k = lr * lr_decay^k (traced)"),
        "max_grad_norm": Option("float", 0.0, "clip the gradient's norm (0: no clipping)",
                                check=lambda v: check_range("algo.max_grad_norm", v, 0)),
    }


def build_pg(v: dict, ctx: BuildContext, name: str):
    config = PGConfig(algo=name, rollouts=v["rollouts"], T_max=v["H"],
                      exploration=v["exploration"], optimizer=v["optimizer"])
    hparams = PGHParams(lr=v["lr"], sigma=param_vector("algo.sigma", v["sigma"], ctx.n_params),
                        env=ctx.env_params, lr_decay=v["lr_decay"],
                        max_norm=v["max_grad_norm"] or np.inf)
    return config, hparams


# Learning-rate defaults: each method's best SGD rate on the synthetic problem at noise 0.003
# in the comparison's half-decade grid (docs/comparison_results.md), rounded down to a decade.
_LR = {"reinforce": 0.01, "gpomdp": 0.01, "enac": 1.0}
_DOC = {"reinforce": "REINFORCE with the optimal baseline (thesis eq 1.19)",
        "gpomdp": "G(PO)MDP with time-dependent baselines (thesis eq 1.20)",
        "enac": "episodic Natural Actor-Critic (thesis eqs 1.21-1.23)"}
for _name in METHODS:
    register_method(Method(
        name=_name, scenarios="groups", config_type=PGConfig, hparams_type=PGHParams,
        options=pg_options(_LR[_name]),
        build=lambda v, ctx, n=_name: build_pg(v, ctx, n), make=make_pg, doc=_DOC[_name],
        steps=lambda c: c.rollouts * c.T_max))
