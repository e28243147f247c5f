"""The environment protocol, where environments import it from: ``mcem_jax.envs.base``.

It lives in :mod:`mcem_jax.core.environment` (the engine imports nothing from this folder, and
this folder imports the engine's protocols: the import graph runs one way)."""

from mcem_jax.core.environment import (Env, ParamError, StepOut, as_reward_vector, register_env,
                                       registered_envs, scale_rewards)

__all__ = ["Env", "ParamError", "StepOut", "as_reward_vector", "register_env",
           "registered_envs", "scale_rewards"]
