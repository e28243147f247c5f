"""A method added by a user: one file and one registration, nothing else touched.

Random search: draw ``K`` candidates ``theta + sigma z``, fly each once without exploration,
move to the best if it beats the current parameters' return.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.base import (Algorithm, Method, Metrics, Option, check_range, param_vector,
                                positive_int, register_method, validated)
from mcem_jax.core.rollout import evaluate


class RSConfig(NamedTuple):
    rollouts: int = 20
    H: int = 50


@validated(lambda hp: check_range("algo.sigma", hp.sigma, 0, lo_open=True))
class RSHParams(NamedTuple):
    sigma: Any
    env: Any


class RSState(NamedTuple):
    theta: jax.Array
    iteration: jax.Array


def make(env, policy, config: RSConfig) -> Algorithm:
    K, H = config.rollouts, config.H

    def init(theta0):
        return RSState(jnp.asarray(theta0, jnp.result_type(float)), jnp.zeros((), jnp.int32))

    def update(state, key, hp):
        k_c, k_e = jax.random.split(key)
        cands = state.theta + hp.sigma * jax.random.normal(k_c, (K,) + state.theta.shape)
        allc = jnp.concatenate([state.theta[None], cands])
        J = jax.vmap(lambda th: evaluate(env, policy, th, k_e, hp.env, n=1, T=H)[0])(allc)
        best = allc[jnp.argmax(J)]
        return RSState(best, state.iteration + 1), Metrics(
            explore_return=jnp.mean(J), rollouts=jnp.asarray(K + 1, jnp.int32),
            env_steps=jnp.asarray((K + 1) * H), step_norm=jnp.linalg.norm(best - state.theta),
            sigma=jnp.mean(hp.sigma))

    return Algorithm(init, update, config)


METHOD = register_method(Method(
    name="random_search", config_type=RSConfig, hparams_type=RSHParams,
    options={"rollouts": Option("int", 20, "candidates", check=positive_int("algo.rollouts")),
             "H": Option("int", 50, "steps per rollout", check=positive_int("algo.H")),
             "sigma": Option("floats", 0.5, "candidate spread")},
    build=lambda v, ctx: (RSConfig(v["rollouts"], v["H"]),
                          RSHParams(param_vector("algo.sigma", v["sigma"], ctx.n_params),
                                    ctx.env_params)),
    make=make))
