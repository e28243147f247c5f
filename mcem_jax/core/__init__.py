"""Floor 1, the pure-JAX core: the contracts (methods, environments, policies), the random
streams, horizons, the streaming statistics, model draws, observation normalising and the
masked rollout loop. Imports nothing else of mcem_jax.
"""
