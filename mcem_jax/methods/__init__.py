"""Floor 2, the methods: MCEM and PoWER (:mod:`.em`) with their accelerations (:mod:`.accel`),
and the comparison methods (:mod:`.baselines`). Imports only :mod:`mcem_jax.core`.

Each method's module registers it (``mcem_jax.core.base.register_method``); importing this
package registers every built-in one.
"""

from mcem_jax.methods import baselines, em, more, reps  # noqa: F401  (registration)


def make_algorithm(env, policy, config, method: str | None = None):
    """The algorithm for a static ``config``: ``mcem_jax.core.base.method_of(config, method)``'s
    ``make`` (``method`` names it when several share a type, as the gradient methods do)."""
    from mcem_jax.core.base import method_of

    return method_of(config, method).make(env, policy, config)
