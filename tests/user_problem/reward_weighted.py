"""A method written as ask, a reducer and tell: one file and one registration.

Reward-weighted averaging of candidates: draw ``m`` candidates ``theta + sigma z_i``, fly each
once without exploration, and move to the average of the offsets weighted by
``w_i = exp(beta (R_i - max_j R_j) / s_R) / sum_j ...`` (``s_R`` the returns' spread), the
softmax of the standardised returns. ``update`` is not written here:
:func:`mcem_jax.training.driver.from_ask_tell` derives it (and the tell that reads results files),
so the method runs under ``run``, ``sweep``, a session and gymnasium.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.base import (Method, Metrics, Option, Plan, check_range, param_vector,
                                positive_int, register_method, validated)
from mcem_jax.core.statistics import returns_reducer
from mcem_jax.training.driver import from_ask_tell


class RWConfig(NamedTuple):
    rollouts: int = 20      # m candidates
    T: int = 100            # steps per candidate


@validated(lambda hp: check_range("algo.sigma", hp.sigma, 0, lo_open=True))
class RWHParams(NamedTuple):
    sigma: Any              # (d,) candidate spread
    beta: Any               # softmax temperature on standardised returns
    env: Any


class RWState(NamedTuple):
    theta: jax.Array
    iteration: jax.Array


def make(env, policy, config: RWConfig):
    m, T = config.rollouts, config.T

    def init(theta0):
        return RWState(jnp.asarray(theta0, jnp.result_type(float)), jnp.zeros((), jnp.int32))

    def ask(state, key, hp) -> Plan:
        k_z, k_r = jax.random.split(key)
        offsets = hp.sigma * jax.random.normal(k_z, (m,) + state.theta.shape, state.theta.dtype)
        return Plan.of_candidates(state.iteration, state.theta, offsets,
                                  jax.random.split(k_r, m), T, key)

    def reducer(state, hp):             # each candidate's return
        return returns_reducer(env.num_rewards, state.theta.dtype)

    def tell(state, plan, reduced, hp):
        R = jnp.sum(reduced.ret, -1)
        good = reduced.finite & jnp.isfinite(R)
        R = jnp.where(good, R, -jnp.inf)
        spread = jnp.std(jnp.where(good, R, 0.0)) + 1e-12
        w = jax.nn.softmax(hp.beta * (R - jnp.max(R)) / spread)
        step = jnp.sum(w[:, None] * plan.eps[:, 0], 0)
        theta = state.theta + jnp.where(jnp.any(good), step, 0.0)   # none usable: stay
        return RWState(theta, state.iteration + 1), Metrics(
            explore_return=jnp.sum(jnp.where(good, R, 0.0)) / jnp.maximum(jnp.sum(good), 1),
            rollouts=jnp.asarray(m, jnp.int32), env_steps=jnp.sum(reduced.steps),
            step_norm=jnp.linalg.norm(theta - state.theta), sigma=jnp.mean(hp.sigma),
            nonfinite_rollouts=jnp.sum(~good))

    return from_ask_tell(env, policy, config, init=init, ask=ask, reducer=reducer, tell=tell)


METHOD = register_method(Method(
    name="reward_weighted", config_type=RWConfig, hparams_type=RWHParams,
    options={"rollouts": Option("int", 20, "candidates", check=positive_int("algo.rollouts")),
             "T": Option("int", 100, "steps per candidate (default: the episode length)",
                         check=positive_int("algo.T"), env_default="episode_length"),
             "sigma": Option("floats", 0.5, "candidate spread"),
             "beta": Option("float", 2.0, "softmax temperature on standardised returns")},
    build=lambda v, ctx: (RWConfig(v["rollouts"], v["T"]),
                          RWHParams(param_vector("algo.sigma", v["sigma"], ctx.n_params),
                                    v["beta"], ctx.env_params)),
    make=make))
