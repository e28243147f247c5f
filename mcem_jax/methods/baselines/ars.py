"""Augmented Random Search (Mania, Guy & Recht, NeurIPS 2018, Algorithm 1, V1 and V1-t).

Each iteration draws ``N`` directions ``delta_k ~ N(0, I)`` (``N = algo.rollouts / 2``) and
flies the antithetic pair ``theta +- nu delta_k`` of each once, without exploration (``nu``:
``algo.sigma``, traced). The pair shares its environment key, so the difference of its returns
sees one noise. With the ``b`` best directions by ``max(r_k+, r_k-)`` (``algo.top``; 0: all
``N``, which is V1),

    theta <- theta + alpha / (b sigma_R) sum_{k in top b} (r_k+ - r_k-) delta_k

``alpha``: ``algo.lr`` (traced); ``sigma_R``: the standard deviation of the ``2 b`` returns
used. ``2 N`` rollouts of ``H`` steps per iteration; any sign of reward. V2 and V2-t
(Algorithm 2: the policy on states normalised by their running mean and standard deviation)
are this method with ``algo.normalize_obs = true``, which any method takes
(:mod:`mcem_jax.core.normalize`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.base import (Algorithm, BuildContext, Method, Metrics, Option, Plan, check_range,
                                param_vector, positive_int, register_method, validated)
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.methods.baselines.black_box import Proposal, make_black_box, per_parameter


class ARSConfig(NamedTuple):
    algo: str = "ars"
    rollouts: int = 16              # 2 N: N antithetic pairs per iteration
    T_max: int = 100                # H: steps per rollout
    top: int = 0                    # b best directions (0: N, ARS V1)

    @property
    def directions(self) -> int:
        return self.rollouts // 2


def check_ars_hparams(hp) -> None:
    check_range("algo.sigma", hp.sigma, 0, lo_open=True)
    check_range("algo.lr", hp.lr, 0, lo_open=True)


@validated(check_ars_hparams)
class ARSHParams(NamedTuple):
    sigma: Any                      # nu: the directions' scale, per parameter
    env: Any
    lr: Any = 0.02                  # alpha: the step size


class ARSState(NamedTuple):
    theta: jax.Array
    iteration: jax.Array


def top_count(config: ARSConfig) -> int:
    return config.top or config.directions


def check_ars_config(config: ARSConfig) -> None:
    if config.rollouts < 2 or config.rollouts % 2 or config.T_max < 1:
        raise ValueError(f"algo.rollouts must be even and >= 2 (antithetic pairs) and algo.H "
                         f">= 1, got {config.rollouts}, {config.T_max}")
    if not 1 <= top_count(config) <= config.directions:
        raise ValueError(f"algo.top = {config.top} must be between 0 and algo.rollouts / 2 = "
                         f"{config.directions}")


def ars_step(delta, r_plus, r_minus, b: int, lr):
    """``alpha / (b sigma_R) sum_{top b} (r+ - r-) delta`` (Mania et al. 2018, Algorithm 1,
    line 7), the top ``b`` by ``max(r+, r-)``; 0 when ``sigma_R`` is 0."""
    order = jnp.argsort(-jnp.maximum(r_plus, r_minus))[:b]
    rp, rm = r_plus[order], r_minus[order]
    sigma_r = jnp.std(jnp.concatenate([rp, rm]))
    scale = jnp.where(sigma_r > 0, lr / (b * jnp.where(sigma_r > 0, sigma_r, 1.0)), 0.0)
    return scale * jnp.einsum("k,kd->d", rp - rm, delta[order]), sigma_r


def make_ars(env: Env, policy: Policy, config: ARSConfig = ARSConfig()) -> Algorithm:
    check_ars_config(config)
    N, H, b = config.directions, config.T_max, top_count(config)

    def init(theta0) -> ARSState:
        return ARSState(jnp.asarray(theta0, jnp.result_type(float)), jnp.zeros((), jnp.int32))

    def propose(state: ARSState, key, hp: ARSHParams) -> Proposal:
        """Candidates ``theta + nu delta_k`` (the first ``N``) then ``theta - nu delta_k``;
        pair ``k``'s two rollouts share a key."""
        theta = state.theta
        k_dir, k_env = jax.random.split(key)
        step = per_parameter(hp.sigma, theta) * jax.random.normal(k_dir, (N,) + theta.shape,
                                                                  theta.dtype)
        offsets = jnp.concatenate([step, -step])
        keys = jax.random.split(k_env, N)
        return Proposal(offsets, theta + offsets, jnp.concatenate([keys, keys]))

    def refit(state: ARSState, plan: Plan, aux, got, hp: ARSHParams):
        nu = per_parameter(hp.sigma, state.theta)
        delta = plan.eps[:N, 0] / nu
        R = jnp.where(got.good, got.ret, 0.0)
        dtheta, sigma_r = ars_step(delta, R[:N], R[N:], b, jnp.asarray(hp.lr, R.dtype))
        ok = jnp.all(got.good)            # a non-finite rollout poisons the pairs: no step
        theta = jnp.where(ok, state.theta + dtheta, state.theta)
        metrics = Metrics.of_candidates(got, theta, state.theta, nu,
                                        dict(reward_std=sigma_r,
                                             best_direction_return=jnp.max(R)))
        return ARSState(theta, state.iteration + 1), metrics

    return make_black_box(env, policy, config, H, init, propose, refit)


def _build_ars(v: dict, ctx: BuildContext):
    config = ARSConfig(rollouts=v["rollouts"], T_max=v["H"], top=v["top"])
    hparams = ARSHParams(sigma=param_vector("algo.sigma", v["sigma"], ctx.n_params),
                         env=ctx.env_params, lr=v["lr"])
    return config, hparams


ARS = register_method(Method(
    name="ars", scenarios="candidates", config_type=ARSConfig, hparams_type=ARSHParams,
    options={"rollouts": Option("int", 16, "2 N: N antithetic pairs of rollouts per iteration",
                                check=positive_int("algo.rollouts", 2)),
             "top": Option("int", 0, "b: the best directions the step uses (0: all, ARS V1)",
                           check=positive_int("algo.top", 0)),
             "H": Option("int", 100, "steps per rollout (default: the episode length)",
                          check=positive_int("algo.H"), env_default="episode_length"),
             "sigma": Option("floats", 0.03, "nu: the directions' scale (traced)"),
             "lr": Option("float", 0.02, "alpha: the step size (traced)")},
    build=_build_ars, make=make_ars, steps=lambda c: c.rollouts * c.T_max,
    doc=("Augmented Random Search, V1 and V1-t; V2 with normalize_obs (Mania, Guy & Recht "
         "2018)")))
