"""A user's own simulator outside JAX, by import path (``env.name =
"external:my_module:make"``).

``make`` (a class or a factory, called with no arguments) returns one environment with
gymnasium's interface: ``observation_space`` (a flat ``Box``), ``action_space`` (``Discrete``
or a flat ``Box``), ``reset(seed=None) -> (obs, info)`` and ``step(action) -> (obs, reward,
terminated, truncated, info)``; subclassing ``gymnasium.Env`` is the easy way. Its copies run
in gymnasium's synchronous vector environment, over ``flights.workers`` processes or on a
Ray cluster, as a gymnasium environment's do (:mod:`mcem_jax.envs.gymnasium_adapter`: the
action spaces, the reward transforms, copy ``i`` seeded ``seed + i``); a worker process or a
Ray actor imports ``my_module`` itself, so it must be importable there (on this machine's
``sys.path``, which worker processes inherit; on every machine of a cluster). Registering the
class with gymnasium (``gymnasium.register``) and naming it ``gymnasium:ID`` is the other
way. The episode length is the probe's ``spec.max_episode_steps`` when it has one. A worked
example: docs/own_problem.md, "A simulator outside JAX".
"""

from __future__ import annotations

from mcem_jax.envs.base import Env, ParamError
from mcem_jax.envs.gymnasium_adapter import host_env


def external_env(path: str, factory) -> Env:
    """The :class:`Env` of ``factory``, found at ``path`` (``"module:ATTR"``; the registry
    imports it, with the one-line errors of every import path), sized by one probe
    instance."""
    name = f"external:{path}"
    try:
        probe = factory()
    except Exception as e:      # noqa: BLE001 - the user's constructor failed
        raise ParamError(f"env.name = {name!r}: calling it failed ({type(e).__name__}: "
                         f"{str(e).splitlines()[0][:160] if str(e) else ''})") from None
    missing = [a for a in ("observation_space", "action_space", "reset", "step")
               if not hasattr(probe, a)]
    if missing:
        raise ParamError(f"env.name = {name!r}: it gives a {type(probe).__name__} without "
                         f"{missing[0]} (a gymnasium.Env is wanted)")
    length = getattr(getattr(probe, "spec", None), "max_episode_steps", None)
    try:
        return host_env(name, name, probe.observation_space, probe.action_space, length)
    finally:
        close = getattr(probe, "close", None)
        if callable(close):
            close()
