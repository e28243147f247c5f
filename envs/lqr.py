"""A linear-quadratic regulator whose reward is its cost: the documentation's worked example of
a problem with a negative reward (docs/own_problem.md, "A cost as the reward").

A double integrator, position ``p`` and velocity ``v``, pushed by ``u`` through an actuator of
gain ``gain``::

    p' = p + dt v,   v' = v + dt (gain u) + noise z,   r = -(p^2 + v^2 + c u^2),

from ``p_0 = 1 + start_noise z_0``, ``v_0 = 0``, for ``episode_length`` steps, with the linear
policy ``u = theta^T (p, v)``. The reward is a cost: PoWER and MCEM read it only with
``algo.kl_bound`` (docs/guide.md, "Rewards of any scale"). :func:`lqr_gain` is the stationary
Riccati gain (the optimum for a long horizon, for the fraction of it a method reaches).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .base import Env, ParamError, register_env

DT = 0.1
LENGTH = 50


class LQRParams(NamedTuple):
    gain: float = 1.0          # actuator gain
    control_cost: float = 0.1  # c
    noise: float = 0.01        # std of the velocity's noise per step
    start_noise: float = 0.1   # std of the start position about 1


def reset(key, params: LQRParams):
    p0 = 1.0 + params.start_noise * jax.random.normal(key)
    x = jnp.stack([p0, jnp.zeros_like(p0)])
    return x, x


def step(state, action, key, params: LQRParams):
    p, v = state
    u = action[0]
    cost = p * p + v * v + params.control_cost * u * u
    x = jnp.stack([p + DT * v, v + DT * params.gain * u + params.noise * jax.random.normal(key)])
    return x, x, -cost[None], jnp.bool_(False)


def check_params(params: LQRParams):
    for name in ("control_cost", "noise", "start_noise"):
        if getattr(params, name) < 0:
            raise ParamError(f"env.{name} must be >= 0, got {getattr(params, name)}")


def lqr_gain(params: LQRParams = LQRParams(), iterations: int = 2000) -> np.ndarray:
    """``theta`` of the stationary LQR controller ``u = -K x`` as the linear policy's
    parameters (``-K``), from the discrete Riccati recursion."""
    a = np.array([[1.0, DT], [0.0, 1.0]])
    b = np.array([[0.0], [DT * params.gain]])
    q, r = np.eye(2), np.array([[params.control_cost]])
    p = q.copy()
    for _ in range(iterations):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    return -k[0]


LQR = register_env(Env(name="lqr", reset=reset, step=step, params_type=LQRParams, obs_size=2,
                       action_size=1, check_params=check_params, nonnegative=False,
                       episode_length=LENGTH))
