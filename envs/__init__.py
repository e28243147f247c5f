"""Environments for mcem-jax, installed as ``mcem_jax.envs``."""

from .base import Env, ParamError, scale_rewards
from .synthetic import SYNTHETIC, SyntheticParams

ENVIRONMENTS = {SYNTHETIC.name: SYNTHETIC}

__all__ = ["Env", "ParamError", "scale_rewards", "SYNTHETIC", "SyntheticParams", "ENVIRONMENTS"]
