"""The 2-D synthetic problem of the thesis (§3.1, after Toussaint & Storkey 2006).

State ``x = [x1, x2]`` (position, velocity), action ``u`` (acceleration):

    x2' = x2 - u + kappa_2,     x1' = x1 - 0.1 * x2' + kappa_1,
    kappa_i ~ N(0, noise^2)  (one independent draw per line),

starting from ``x1 = 1 + N(0, start_noise^2)``, ``x2 = 0``; target ``[0, 0]``.

Rewards (of the state reached, ``x' = x_{t+1}``):
  * smooth: ``r = exp(-0.5 * ||x'||^2 / width^2)`` with ``width = 0.03``;
  * sparse: ``r = 1`` if ``||x'||_2 < radius`` (0.1) else 0.

The squashing ``u = sigmoid((theta + eps)^T x) - 0.5`` belongs to the policy
(see :func:`mcem_jax.core.policies.sigmoid_linear`), not to the environment.

Choices where the thesis is silent (documented in the README):
  * the two lines get independent noise draws;
  * the start noise is ``start_noise = 0.01`` on ``x1`` only;
  * the reward is that of the state reached by the step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.policies import sigmoid_linear

from .base import Env, ParamError, register_env


class SyntheticParams(NamedTuple):
    noise: float = 0.003        # sigma_kappa, std of the dynamics noise
    start_noise: float = 0.01   # std of x1 at the start
    x1_start: float = 1.0
    sparse: bool = False        # sparse (indicator) reward instead of the smooth one
    width: float = 0.03         # smooth reward: exp(-0.5 ||x||^2 / width^2)
    radius: float = 0.1         # sparse reward: 1 inside ||x|| < radius


def reset(key, params: SyntheticParams):
    x1 = params.x1_start + params.start_noise * jax.random.normal(key, ())
    x = jnp.stack([x1, jnp.zeros_like(x1)])
    return x, x


def reward(x, params: SyntheticParams):
    sq = jnp.sum(x * x)
    smooth = jnp.exp(-0.5 * sq / (params.width * params.width))
    sparse = (jnp.sqrt(sq) < params.radius).astype(x.dtype)
    return jnp.where(params.sparse, sparse, smooth)


def noise(key, params: SyntheticParams):
    """One step's standard-normal draws ``(z1, z2)``; ``kappa = noise * z``."""
    return jax.random.normal(key, (2,), jnp.result_type(float))


def step_noise(state, action, z, params: SyntheticParams):
    """The step given its draws (:func:`noise`)."""
    kappa = params.noise * z.astype(state.dtype)
    u = jnp.reshape(action, ())
    x2 = state[1] - u + kappa[1]
    x1 = state[0] - 0.1 * x2 + kappa[0]
    x = jnp.stack([x1, x2])
    return x, x, reward(x, params)[None], jnp.zeros((), bool)


def step(state, action, key, params: SyntheticParams):
    return step_noise(state, action, noise(key, params), params)


def check_params(params: SyntheticParams):
    for name in ("noise", "start_noise"):
        if getattr(params, name) < 0:
            raise ParamError(f"env.{name} must be >= 0, got {getattr(params, name)}")
    for name in ("width", "radius"):
        if getattr(params, name) <= 0:
            raise ParamError(f"env.{name} must be > 0, got {getattr(params, name)}")


SYNTHETIC = register_env(Env(
    name="synthetic",
    reset=reset,
    step=step,
    params_type=SyntheticParams,
    obs_size=2,
    action_size=1,
    num_rewards=1,
    check_params=check_params,
    noise=noise,
    step_noise=step_noise,
    policy=lambda env: sigmoid_linear(env.obs_size),
    # with blocked hash draws, rollouts last took 1.05x the time at m = 256, 0.96x at 1024,
    # 0.82x at 4096 (docs/bench_results.md, "Rollouts first or last")
    rollouts_last=1024,
    # two steps an iteration of the rollout loop from 1024 rollouts on: fewer kernels a step
    # and a faster update there, the same numbers bit for bit; below, the time is level and
    # the longer compile is not worth it (the default run's cold start; docs/formulations.md)
    unroll=2,
    unroll_from=1024,
    episode_length=100,          # the thesis's horizon (section 3.1)
))
