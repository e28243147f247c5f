"""A 1-D movement primitive to learn, after the sample problem of Kober & Peters's PoWER code.

A point ``y`` starts at 0 and should reach the goal ``g`` (1) and stay there, moving with the
velocity the primitive gives. The primitive is ``N = 10`` normalised Gaussian basis functions
of the phase ``s = t / duration``, centres evenly over ``[0, 1]``:

    phi_i(s) = exp(-(s - c_i)^2 / (2 h^2)) / sum_j exp(-(s - c_j)^2 / (2 h^2)),   h = 1 / N,
    u_t = theta . phi(s_t)          (the linear policy: the observation is phi(s_t)),
    y_{t+1} = y_t + speed * u_t / duration + noise * z_t,

and each step earns ``r_t = exp(-(y_{t+1} - g)^2 / (2 width^2) - effort * u_t^2 / 2)`` in
``(0, 1]``: near the goal, without large velocities. The observation does not depend on the
state, so the policy is open loop (a movement primitive, as in Kober's sample); its weights
start at 0 (``y`` stays at 0, reward ``exp(-g^2 / (2 width^2))`` a step).

The reward grows during an episode as ``y`` nears the goal. That is what makes this problem a
test of MCEM's random horizons: a longer rollout has a higher reward per step whatever its
weights, which the ranking of rollouts for selection and reuse has to correct for
(``algo.score = "detrended"``). With ``noise = 0`` the return is deterministic and smooth in
``theta``, so its optimum is found by gradient ascent (``scripts/mcem_ablations.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.policies import linear

from .base import Env, ParamError, register_env

N_BASIS = 10


class PrimitiveParams(NamedTuple):
    goal: float = 1.0           # g
    width: float = 0.3          # of the reward around the goal
    effort: float = 0.01        # weight of the squared velocity in the reward
    duration: float = 100.0     # steps over which the phase runs from 0 to 1
    speed: float = 10.0         # distance per episode at u = 1
    noise: float = 0.0          # std of the position noise per step


def features(t, params: PrimitiveParams):
    """``phi(t / duration)``, the normalised basis functions (``(N,)``)."""
    s = jnp.asarray(t, jnp.result_type(float)) / params.duration
    c = jnp.linspace(0.0, 1.0, N_BASIS)
    a = -0.5 * (s - c) ** 2 * N_BASIS ** 2
    return jax.nn.softmax(a)


def reset(key, params: PrimitiveParams):
    state = (jnp.zeros((), jnp.int32), jnp.zeros((), jnp.result_type(float)))
    return state, features(0, params)


def noise(key, params: PrimitiveParams):
    return jax.random.normal(key, (), jnp.result_type(float))


def step_noise(state, action, z, params: PrimitiveParams):
    t, y = state
    u = jnp.reshape(action, ()).astype(y.dtype)
    y = y + params.speed * u / params.duration + params.noise * jnp.asarray(z, y.dtype)
    r = jnp.exp(-0.5 * (y - params.goal) ** 2 / params.width ** 2 - 0.5 * params.effort * u * u)
    t = t + 1
    return (t, y), features(t, params), r[None], jnp.zeros((), bool)


def step(state, action, key, params: PrimitiveParams):
    return step_noise(state, action, noise(key, params), params)


def check_params(params: PrimitiveParams):
    for name in ("width", "duration"):
        if getattr(params, name) <= 0:
            raise ParamError(f"env.{name} must be > 0, got {getattr(params, name)}")
    for name in ("effort", "noise"):
        if getattr(params, name) < 0:
            raise ParamError(f"env.{name} must be >= 0, got {getattr(params, name)}")


PRIMITIVE = register_env(Env(
    name="movement_primitive",
    reset=reset,
    step=step,
    params_type=PrimitiveParams,
    obs_size=N_BASIS,
    action_size=1,
    num_rewards=1,
    check_params=check_params,
    noise=noise,
    step_noise=step_noise,
    policy=lambda env: linear(env.obs_size),
    episode_length=100,
))
