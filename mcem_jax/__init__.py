"""mcem-jax: Monte Carlo EM and PoWER episodic policy search in JAX.

The public surface::

    from mcem_jax import get_env, get_policy, make_em, EMConfig, EMHParams
    alg = make_em(env, policy, EMConfig(algo="mcem", rollouts=50, T_max=100))
    state = alg.init(theta0)
    state, metrics = jax.jit(alg.update)(state, key, EMHParams(gamma, delta, sigma, env_params))

and, for whole experiments, ``load_runs`` (configs), ``train`` and ``train_batch`` (runs that
differ only in traced values, as one compiled program).
"""

from mcem_jax.algorithms.em import EMConfig, EMHParams, EMState, make_em
from mcem_jax.config import ConfigError, load_runs
from mcem_jax.registry import get_env, get_policy
from mcem_jax.train import TrainingError, train, train_batch

__all__ = ["EMConfig", "EMHParams", "EMState", "make_em", "ConfigError", "load_runs",
           "get_env", "get_policy", "TrainingError", "train",
           "train_batch"]
__version__ = "0.1.0"
