"""The engine on brax environments: ``from_brax(env)`` wraps any ``brax.envs.base.Env``.

brax's ``reset(rng) -> State`` and ``step(state, action) -> State`` become the engine's
``reset(key, params) -> (state, obs)`` and ``step(state, action, key, params) -> (state, obs,
reward, done)``. The brax ``State`` is the engine's state, and ``obs``, ``reward`` and ``done``
are read from it. A brax environment keeps its own randomness (in ``State.info``) and its own
parameters, so the engine's per-step key is unused and ``params`` is the empty
:class:`BraxParams`: nothing in a brax environment is traced data, and a sweep over its physics
means one environment per value. Rewards are brax's, so MCEM needs them non-negative (it says so
otherwise).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from .base import Env


class BraxParams(NamedTuple):
    """A brax environment's parameters are its own: none are traced."""


def from_brax(make_env: Callable[[], object], name: str, obs_size: int, action_size: int) -> Env:
    """An engine :class:`~.base.Env` around the brax environment ``make_env()`` (built on first
    use, so that importing this module does not import brax)."""

    def reset(key, params):
        state = make_env().reset(key)
        return state, state.obs

    def step(state, action, key, params):
        new = make_env().step(state, jnp.reshape(action, (action_size,)))
        return new, new.obs, jnp.reshape(new.reward, (1,)), new.done > 0

    return Env(name=name, reset=reset, step=step, params_type=BraxParams, obs_size=obs_size,
               action_size=action_size, num_rewards=1, check_params=lambda p: None)
