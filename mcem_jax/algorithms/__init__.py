"""MCEM and PoWER (:mod:`.em`), registered as ``mcem_jax.base.Method`` objects by their module."""

from mcem_jax.algorithms import em  # noqa: F401  (registration)


def make_algorithm(env, policy, config, method: str | None = None):
    """The algorithm for a static ``config``: the registered method whose ``config_type`` it
    is (``method`` names it when several share a type, as the gradient methods do)."""
    from mcem_jax.base import registered_methods

    methods = registered_methods()
    if method is not None:
        return methods[method].make(env, policy, config)
    name = getattr(config, "algo", None)
    if name in methods and isinstance(config, methods[name].config_type):
        return methods[name].make(env, policy, config)
    for m in methods.values():
        if type(config) is m.config_type:
            return m.make(env, policy, config)
    raise TypeError(f"no registered method takes a config of type {type(config).__name__}")
