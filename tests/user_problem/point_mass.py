"""A user's own problem, written against mcem_jax's public contract only (tests copy this file
into a folder outside the repository): a 1-D point mass pushed towards a target.

    x' = x + 0.1 v,   v' = v + 0.1 u + noise * N(0, 1),   r = exp(-(x' - target)^2 / 0.1)
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax import Env
from mcem_jax.core.policies import linear
from mcem_jax.envs import ParamError


class PointParams(NamedTuple):
    target: float = 1.0
    noise: float = 0.01


def reset(key, params):
    s = jnp.zeros(2)
    return s, jnp.concatenate([s, jnp.ones(1)])


def step(state, action, key, params):
    x, v = state
    u = jnp.clip(jnp.reshape(action, ()), -2.0, 2.0)
    v = v + 0.1 * u + params.noise * jax.random.normal(key, ())
    x = x + 0.1 * v
    s = jnp.stack([x, v])
    r = jnp.exp(-(x - params.target) ** 2 / 0.1)
    return s, jnp.concatenate([s - jnp.stack([params.target, 0.0]), jnp.ones(1)]), r[None], \
        jnp.zeros((), bool)


def check(params):
    if params.noise < 0:
        raise ParamError(f"env.noise must be >= 0, got {params.noise}")


ENV = Env(name="point_mass", reset=reset, step=step, params_type=PointParams, obs_size=3,
          action_size=1, check_params=check, policy=lambda env: linear(3))


def make_env():
    """The same environment from a callable (``env.name = "point_mass:make_env"``)."""
    return ENV


def gain_policy(env, scale: float = 1.0):
    """A policy factory with an option (``policy.scale``)."""
    base = linear(env.obs_size)
    return base.__class__(f"gain*{scale}", base.n_params,
                          lambda theta, obs: scale * base.apply(theta, obs),
                          base.channel_of_param)


NOT_AN_ENV = 42


def wrong_size(env):
    """A policy for another observation size (5, not 3)."""
    return linear(5)
