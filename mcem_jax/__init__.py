"""mcem-jax: Monte Carlo EM and PoWER episodic policy search in JAX.

The public surface::

    from mcem_jax import get_env, get_policy, make_em, EMConfig, EMHParams
    alg = make_em(env, policy, EMConfig(algo="mcem", rollouts=50, T_max=100))
    state = alg.init(theta0)
    state, metrics = jax.jit(alg.update)(state, key, EMHParams(gamma, delta, sigma, env_params))

PoWER is ``make_em(env, policy, PoWERConfig(H=100))`` with ``PoWERHParams(sigma, env_params)``.
For whole experiments: ``load_runs`` (configs) or ``make_run`` (objects), then ``train``,
``train_batch`` (runs that differ only in traced values, as one compiled program) or
``mcem_jax.sweep.run_sweep``. Methods are ``mcem_jax.base.Method`` objects (``register_method``).
"""

from mcem_jax.algorithms.em import (EMConfig, EMHParams, EMState, PoWERConfig, PoWERHParams,
                                    make_em)
from mcem_jax.base import Algorithm, Method, Metrics, Option, Plan, Results, register_method
from mcem_jax.config import ConfigError, load_runs
from mcem_jax.environment import Env, register_env
from mcem_jax.experiment import Run, make_run
from mcem_jax.policies import Policy
from mcem_jax.registry import get_env, get_policy
from mcem_jax.train import TrainingError, train, train_batch

__all__ = ["EMConfig", "EMHParams", "EMState", "PoWERConfig", "PoWERHParams", "make_em",
           "Algorithm", "Method", "Metrics", "Option", "Plan", "Results", "register_method",
           "ConfigError",
           "load_runs", "Env", "register_env", "Run", "make_run", "Policy", "get_env",
           "get_policy", "TrainingError", "train", "train_batch"]
__version__ = "0.1.0"
