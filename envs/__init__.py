"""Environments for mcem-jax, installed as ``mcem_jax.envs``."""

from .base import Env, ParamError, scale_rewards
from .helicopter import HELICOPTER, HELICOPTER_CHANNELS, HELICOPTER_EXPCOST, HelicopterParams
from .robba import ROBBA, RobBaParams
from .robba_mjx import ROBBA_MJX
from .synthetic import SYNTHETIC, SyntheticParams

# Environments a config can name (each has a default policy in mcem_jax.registry).
ENVIRONMENTS = {e.name: e for e in (SYNTHETIC, HELICOPTER, HELICOPTER_CHANNELS, HELICOPTER_EXPCOST,
                                    ROBBA, ROBBA_MJX)}

__all__ = ["Env", "ParamError", "scale_rewards", "SYNTHETIC", "SyntheticParams", "HELICOPTER",
           "HELICOPTER_CHANNELS", "HELICOPTER_EXPCOST", "HelicopterParams", "ROBBA", "RobBaParams", "ROBBA_MJX",
           "ENVIRONMENTS"]
