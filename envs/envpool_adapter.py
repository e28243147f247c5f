"""EnvPool's tasks by name (``env.name = "envpool:HalfCheetah-v5"``), flown outside JAX.

EnvPool (Weng et al. 2022) steps its copies in a C++ thread pool, without Python between the
steps: its MuJoCo, classic-control and Atari tasks are its own C++ ports of gymnasium's, so
they are named apart from ``gymnasium:ID``. Everything else is a gymnasium environment's
(:mod:`mcem_jax.envs.gymnasium_adapter`: the action spaces, ``env.reward_shift``,
``reward_exp``, ``return_exp``, copy ``i`` seeded ``seed + i``); ``flights.workers`` (or
``env.workers``) is the pool's thread count, which changes no number. How far a port's
numbers are from gymnasium's: docs/guide.md, "Flights".
"""

from __future__ import annotations

import warnings

from mcem_jax.envs.base import Env, ParamError
from mcem_jax.envs.gymnasium_adapter import host_env


def envpool_env(task_id: str) -> Env:
    """The :class:`Env` of EnvPool's ``task_id`` (its sizes from its spec)."""
    try:
        import envpool
    except ImportError:
        raise ParamError("env.name = 'envpool:...' needs EnvPool: pip install -e "
                         "'.[envpool]'") from None
    if task_id not in envpool.list_all_envs():
        raise ParamError(f"env.name = 'envpool:{task_id}': EnvPool has no such task (e.g. "
                         "HalfCheetah-v5, Hopper-v5, Swimmer-v5, CartPole-v1)")
    with warnings.catch_warnings():          # EnvPool's float64 bounds, cast by gymnasium
        warnings.filterwarnings("ignore", "Box .* precision lowered", UserWarning)
        spec = envpool.make_spec(task_id, num_envs=1)
    length = getattr(spec.config, "max_episode_steps", None)
    return host_env(f"envpool:{task_id}", task_id, spec.observation_space,
                    spec.action_space, length, pool="envpool")
