"""mcem-jax: Monte Carlo EM and PoWER episodic policy search in JAX.

The public surface::

    from mcem_jax import get_env, get_policy, make_em, EMConfig, EMHParams
    alg = make_em(env, policy, EMConfig(algo="mcem", rollouts=50, T_max=100))
    state = alg.init(theta0)
    state, metrics = jax.jit(alg.update)(state, key, EMHParams(gamma, delta, sigma, env_params))

PoWER is ``make_em(env, policy, PoWERConfig(H=100))`` with ``PoWERHParams(sigma, env_params)``.
For whole experiments: ``load_runs`` (configs) or ``make_run`` (objects), then ``train``,
``train_batch`` (runs that differ only in traced values, as one compiled program) or
``mcem_jax.experiments.sweep.run_sweep``. Methods are ``mcem_jax.core.base.Method`` objects (``register_method``).

The package is laid out by layers, each importing only those below it (``docs/design.md``,
"Layers"): ``core`` (pure JAX), ``methods``, ``training``, ``experiments``, ``cli``. The
module paths from before that layout keep working (:mod:`mcem_jax._moved`).
"""

from mcem_jax import _moved

_moved.install()

from mcem_jax.core.base import (Algorithm, Method, Metrics, Option, Plan, Results,  # noqa: E402
                                register_method)
from mcem_jax.core.environment import Env, register_env  # noqa: E402
from mcem_jax.core.policies import Policy  # noqa: E402
from mcem_jax.experiments.config import ConfigError, load_runs  # noqa: E402
from mcem_jax.experiments.registry import get_env, get_policy  # noqa: E402
from mcem_jax.methods.em import (EMConfig, EMHParams, EMState, PoWERConfig,  # noqa: E402
                                 PoWERHParams, REPSConfig, make_em)
from mcem_jax.training.loop import TrainingError, train, train_batch  # noqa: E402
from mcem_jax.training.run import Run, make_run  # noqa: E402

__all__ = ["EMConfig", "EMHParams", "EMState", "PoWERConfig", "PoWERHParams", "REPSConfig",
           "make_em",
           "Algorithm", "Method", "Metrics", "Option", "Plan", "Results", "register_method",
           "ConfigError",
           "load_runs", "Env", "register_env", "Run", "make_run", "Policy", "get_env",
           "get_policy", "TrainingError", "train", "train_batch"]
from mcem_jax._version import __version__  # noqa: E402
