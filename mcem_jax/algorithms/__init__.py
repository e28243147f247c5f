"""The algorithms by name: MCEM and PoWER (:mod:`.em`) and the comparison methods
(:mod:`mcem_jax.baselines`), all ``init(theta0)`` / ``update(state, key, hparams)``."""

EM_METHODS = ("mcem", "power")
GRADIENT_METHODS = ("reinforce", "gpomdp", "enac", "fd")
ALL_METHODS = EM_METHODS + GRADIENT_METHODS + ("cem",)


def make_algorithm(env, policy, config):
    """The algorithm a static config names: ``EMConfig`` -> MCEM/PoWER, ``PGConfig`` ->
    REINFORCE/G(PO)MDP/eNAC/finite differences, ``CEMConfig`` -> the cross-entropy method."""
    from mcem_jax.algorithms.em import EMConfig, make_em
    from mcem_jax.baselines.cem import CEMConfig, make_cem
    from mcem_jax.baselines.finite_differences import make_fd
    from mcem_jax.baselines.gradients import PGConfig, make_pg

    if isinstance(config, EMConfig):
        return make_em(env, policy, config)
    if isinstance(config, PGConfig):
        return (make_fd if config.algo == "fd" else make_pg)(env, policy, config)
    if isinstance(config, CEMConfig):
        return make_cem(env, policy, config)
    raise TypeError(f"no algorithm for config {config!r}")
