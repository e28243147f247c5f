"""Environments for mcem-jax, installed as ``mcem_jax.envs``."""

from .base import Env, ParamError, scale_rewards
from .helicopter import HELICOPTER, HelicopterParams
from .synthetic import SYNTHETIC, SyntheticParams

# Environments a config can name (each has a default policy in mcem_jax.registry). The
# helicopter simulator is complete but waits for its block policy and reward channels (issue 7).
ENVIRONMENTS = {SYNTHETIC.name: SYNTHETIC}

__all__ = ["Env", "ParamError", "scale_rewards", "SYNTHETIC", "SyntheticParams", "HELICOPTER",
           "HelicopterParams", "ENVIRONMENTS"]
