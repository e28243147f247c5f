"""The comparison methods: likelihood-ratio policy gradients, finite differences and the
cross-entropy method, each a ``mcem_jax.base.Method`` registered by its own module."""

from mcem_jax.baselines import cem, finite_differences, gradients  # noqa: F401  (registration)
