"""The comparison methods: likelihood-ratio policy gradients, finite differences, the
cross-entropy method and evosax's evolution strategies (``evosax:NAME``), each a
``mcem_jax.base.Method`` (or family) registered by its own module."""

from mcem_jax.baselines import (cem, evosax_strategies, finite_differences,  # noqa: F401
                                gradients)
