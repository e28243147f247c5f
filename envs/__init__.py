"""Environments for mcem-jax, installed as ``mcem_jax.envs``. Each module registers its
environments (:func:`register_env`), which a config then names by ``env.name``."""

from .base import Env, ParamError, register_env, registered_envs, scale_rewards
from .movement_primitive import PRIMITIVE, PrimitiveParams
from .lqr import LQR, LQRParams, lqr_gain
from .helicopter import HELICOPTER, HELICOPTER_CHANNELS, HELICOPTER_EXPCOST, HelicopterParams
from .robba import ROBBA, RobBaParams
from .robba_mjx import ROBBA_MJX
from .synthetic import SYNTHETIC, SyntheticParams

__all__ = ["Env", "ParamError", "register_env", "registered_envs", "scale_rewards", "SYNTHETIC",
           "SyntheticParams", "HELICOPTER", "HELICOPTER_CHANNELS", "HELICOPTER_EXPCOST",
           "HelicopterParams", "ROBBA", "RobBaParams", "ROBBA_MJX", "PRIMITIVE", "PrimitiveParams", "LQR",
           "LQRParams", "lqr_gain"]
