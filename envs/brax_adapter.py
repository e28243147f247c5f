"""The engine on brax environments: ``from_brax(make_env)`` wraps any ``brax.envs.base.Env``,
and ``brax_env(name)`` any environment brax registers (``env.name = "brax:NAME"`` in a config).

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

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from .base import Env, ParamError

BACKENDS = ("generalized", "positional", "spring", "mjx")
# the episode brax's own trainers fly by default (``brax.training.agents.*.train``'s
# ``episode_length``); brax environments declare none of their own
BRAX_EPISODE_LENGTH = 1000


class BraxParams(NamedTuple):
    """A brax environment's parameters are its own: none are traced."""


def from_brax(make_env: Callable[[], object], name: str, obs_size: int | None = None,
              action_size: int | None = None, policy=None, nonnegative: bool = False,
              episode_length: int | None = BRAX_EPISODE_LENGTH) -> Env:
    """An engine :class:`~.base.Env` around the brax environment ``make_env()``.

    Sizes left ``None`` are read from the brax environment (``observation_size``,
    ``action_size``; this builds it); sizes given are checked against it when it is first
    built, with a ``ValueError`` naming the size that differs. ``episode_length``: the
    episode the environment declares (by default the 1000 steps of brax's trainers)."""
    checked = []

    def built():
        # built eagerly even when first called inside a trace: brax builds its system with jnp
        # ops, which inside jit would be tracers cached (and leaked) by make_env's cache
        with jax.ensure_compile_time_eval():
            env = make_env()
        if not checked:
            for what, given, actual in (("obs_size", obs_size, env.observation_size),
                                        ("action_size", action_size, env.action_size)):
                if given is not None and given != actual:
                    raise ValueError(f"from_brax({name!r}): {what} = {given}, but the brax "
                                     f"environment has {actual}")
            checked.append(True)
        return env

    if obs_size is None or action_size is None:
        env = built()
        obs_size, action_size = int(env.observation_size), int(env.action_size)

    def reset(key, params):
        state = built().reset(key)
        return state, state.obs

    def step(state, action, key, params):
        new = built().step(state, jnp.reshape(action, (action_size,)))
        return new, new.obs, jnp.reshape(new.reward, (1,)), new.done > 0

    return Env(name=name, reset=reset, step=step, params_type=BraxParams, obs_size=obs_size,
               action_size=action_size, num_rewards=1, check_params=lambda p: None,
               policy=policy, nonnegative=nonnegative, episode_length=episode_length)


@functools.lru_cache(maxsize=None)
def brax_env(name: str, backend: str = "generalized") -> Env:
    """brax's registered environment ``name`` on ``backend``, as an engine ``Env`` named
    ``brax:NAME`` (its default policy: linear from the observation to the action). Raises
    :class:`~.base.ParamError` for an unknown name or backend."""
    from brax import envs

    if backend not in BACKENDS:
        raise ParamError(f"env.backend must be one of {list(BACKENDS)}, got {backend!r}")
    known = sorted(envs._envs)      # brax's registry (brax.envs.register_environment)
    if name not in known:
        raise ParamError(f"env.name = 'brax:{name}': brax has no environment {name!r}; "
                         f"known: {known}")
    make = functools.lru_cache(maxsize=None)(
        lambda: envs.get_environment(name, backend=backend))
    return from_brax(make, f"brax:{name}")
