"""The environment protocol: pure functions of (state, action, key, params).

An environment is a bundle of pure functions, with its physical and noise
parameters passed as a pytree argument (as in gymnax's ``EnvParams``), never
captured in a closure, so that a sweep over them is a ``vmap``:

    state, obs = env.reset(key, params)
    state, obs, reward, done = env.step(state, action, key, params)

``reward`` has shape ``(env.num_rewards,)``: one channel per parameter block
of the policy (the helicopter has four; most environments have one). Rewards
must be non-negative for the EM update. ``done`` is a boolean scalar; a done
rollout is masked from the following step on.

An environment may also define ``score(state, params)``: the per-step measure of
performance of the state a step reached, reported by evaluation when it
differs from the learning reward (the helicopter learns from non-negative
reward channels and is scored by the competition's cost). Without it the
score of a step is the sum of its reward channels.

An environment carries the policy it is learned with by default, ``policy(env) -> Policy``
(``None``: a linear policy from the observation to the action). Registering it
(:func:`register_env`) lets a config name it; a config can also name any environment by import
path (``env.name = "package.module:ATTR"``).

An environment may also split its step into a draw and a deterministic transition,
``noise(key, params)`` (one step's random inputs, a pytree) and
``step_noise(state, action, noise, params)``, with ``step(state, action, key, params) ==
step_noise(state, action, noise(key, params), params)``. A rollout with blocked random numbers
(``algo.rng_block``) then draws a whole block's noise in one batch, outside the steps' loop.

The protocol lives in the engine, and the environments of ``envs/`` (installed as
``mcem_jax.envs``, which re-exports it as ``mcem_jax.envs.base``) import it: the engine
imports nothing from ``envs/`` and finds its environments by registered name
(:mod:`mcem_jax.experiments.registry`), so the import graph between the two folders runs one way.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class ParamError(ValueError):
    """An environment parameter is unknown or out of range."""


@dataclasses.dataclass(frozen=True)
class Env:
    """A stateless environment: everything it computes depends on its arguments.

    Attributes:
      name: registry name.
      reset: ``(key, params) -> (state, obs)``.
      step: ``(state, action, key, params) -> (state, obs, reward, done)``.
      params_type: the NamedTuple class of the parameters (its defaults are
        the environment's defaults).
      obs_size, action_size, num_rewards: static sizes.
      check_params: ``params -> None``; raises :class:`ParamError` naming the
        field for a value out of range (called on the host, before tracing).
      score: ``(state, params) -> scalar``, the evaluation measure of the state
        a step reached (``None``: the sum of the step's rewards).
      policy: ``env -> Policy``, the policy it is learned with by default (``None``: linear).
      nonnegative: its rewards are ``>= 0``, as the EM methods need (``False`` for an
        environment whose reward is a cost, such as the helicopter's competition return).
      noise, step_noise: optional, together: ``(key, params) -> noise`` and
        ``(state, action, noise, params) -> (state, obs, reward, done)``, the step as a
        draw and a deterministic transition (``step`` must equal their composition).
      external: for an environment that runs outside JAX (``gymnasium:ID``), the object
        that flies batches of rollouts on the host (``fly``, ``flown``; :mod:`mcem_jax.training.driver`);
        ``reset`` and ``step`` are then placeholders, and training goes through ``ask``/``tell``.
      rollouts_last: from this many rollouts in a batch on, its steps run faster with the
        rollouts last in the arrays (``algo.rollout_axis = "auto"`` then takes ``"last"``);
        0: never. Declared from ``scripts/bench.py``'s layout table.
      unroll, unroll_from: steps per iteration of the rollout loop (``lax.scan``'s
        ``unroll``) in batches of at least ``unroll_from`` rollouts: XLA:CPU fuses the
        elementwise work of those steps together, so a step runs fewer kernels, and the loop
        compiles to more code (speed only; the synthetic problem's numbers are the same bit for
        bit, tested). 1: one step an iteration. Declared from ``scripts/bench_formulations.py``.
      episode_length: the steps of one of its episodes (``None``: it declares none). A config
        that gives no ``train.eval_steps``, ``algo.T_max`` or ``algo.H`` takes this (else 100),
        and its resolved ``config.toml`` lists those keys under ``from_env``.
    """

    name: str
    reset: Callable[..., Any]
    step: Callable[..., Any]
    params_type: type
    obs_size: int
    action_size: int
    num_rewards: int = 1
    check_params: Callable[[Any], None] = lambda params: None
    score: Callable[[Any, Any], Any] | None = None
    noise: Callable[[Any, Any], Any] | None = None
    step_noise: Callable[..., Any] | None = None
    policy: Callable[["Env"], Any] | None = None
    nonnegative: bool = True
    external: Any = None
    rollouts_last: int = 0
    episode_length: int | None = None
    unroll: int = 1
    unroll_from: int = 1

    def __post_init__(self):
        if (self.noise is None) != (self.step_noise is None):
            raise ValueError(f"environment {self.name!r}: give both noise and step_noise, "
                             "or neither")
        for field in ("unroll", "unroll_from"):
            u = getattr(self, field)
            if isinstance(u, bool) or not isinstance(u, int) or u < 1:
                raise ValueError(f"environment {self.name!r}: {field} must be a positive "
                                 f"integer, got {u!r}")
        n = self.episode_length
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"environment {self.name!r}: episode_length must be a positive "
                             f"integer or None, got {n!r}")

    def step_score(self, state, reward, params):
        """The score of a step that reached ``state`` with ``reward``."""
        return jnp.sum(reward) if self.score is None else self.score(state, params)

    def default_params(self):
        return self.params_type()

    def make_params(self, **values):
        """Build a params pytree from keyword values, with clear errors."""
        fields = self.params_type._fields
        unknown = sorted(set(values) - set(fields))
        if unknown:
            raise ParamError(
                f"unknown parameter(s) {unknown} for environment '{self.name}'; "
                f"known: {list(fields)}")
        defaults = self.params_type()
        converted = {}
        for name, value in values.items():
            default = getattr(defaults, name)
            if isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ParamError(f"env.{name} must be true or false, got {value!r}")
                converted[name] = value
            elif isinstance(default, (int, float)):
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ParamError(f"env.{name} must be a number, got {value!r}")
                if isinstance(default, int) and not isinstance(value, int):
                    raise ParamError(f"env.{name} must be an integer, got {value!r}")
                if isinstance(value, float) and not math.isfinite(value):
                    raise ParamError(f"env.{name} must be a finite number, got {value!r}")
                converted[name] = float(value) if isinstance(default, float) else value
            elif isinstance(default, (np.ndarray, jax.Array, tuple, list)) and not isinstance(
                    value, (np.ndarray, jax.Array)):
                converted[name] = _array_param(name, value, np.shape(default))
            else:
                converted[name] = value
        params = defaults._replace(**converted)
        self.check_params(params)
        return params


def _array_param(name: str, value, shape) -> np.ndarray:
    """A list from a config for an array parameter: numbers only, of the default's shape."""
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ParamError(f"env.{name} must be an array of numbers of shape {shape}, "
                         f"got {value!r}") from None
    if arr.shape != tuple(shape):
        raise ParamError(f"env.{name} must have shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParamError(f"env.{name} must be finite, got {value!r}")
    return arr


_ENVIRONMENTS: dict[str, Env] = {}


def register_env(env: Env) -> Env:
    """Make ``env`` findable by ``env.name = env.name`` in configs; returns it."""
    if not isinstance(env, Env):
        raise TypeError(f"register_env expects an Env, got {type(env).__name__}")
    _ENVIRONMENTS[env.name] = env
    return env


def registered_envs() -> dict[str, Env]:
    """Every registered environment by name (the built-ins once ``mcem_jax.envs`` is imported,
    and any a user or a test registered)."""
    return dict(_ENVIRONMENTS)


class StepOut(NamedTuple):
    state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def scale_rewards(env: Env, factor: float, shift: float = 0.0) -> Env:
    """The same environment with every reward ``r`` replaced by ``factor * r + shift``."""

    def scaled(step):
        def step_(state, action, key_or_noise, params):
            state, obs, reward, done = step(state, action, key_or_noise, params)
            return state, obs, reward * factor + shift, done
        return step_

    name = f"{env.name}*{factor}" + (f"+{shift}" if shift else "")
    return dataclasses.replace(env, name=name, step=scaled(env.step),
                               step_noise=env.step_noise and scaled(env.step_noise))


def as_reward_vector(reward, num_rewards: int) -> jax.Array:
    """Rewards as a ``(num_rewards,)`` vector (a scalar is one channel)."""
    return jnp.reshape(jnp.asarray(reward), (num_rewards,))
