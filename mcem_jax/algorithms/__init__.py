"""MCEM and PoWER (:mod:`.em`), registered as ``mcem_jax.base.Method`` objects by their module."""

from mcem_jax.algorithms import em  # noqa: F401  (registration)


def make_algorithm(env, policy, config, method: str | None = None):
    """The algorithm for a static ``config``: ``mcem_jax.base.method_of(config, method)``'s
    ``make`` (``method`` names it when several share a type, as the gradient methods do)."""
    from mcem_jax.base import method_of

    return method_of(config, method).make(env, policy, config)
