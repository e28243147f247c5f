"""The comparison methods: likelihood-ratio policy gradients, finite differences, the
cross-entropy method, Augmented Random Search and evosax's evolution strategies (``evosax:NAME``), each a
``mcem_jax.core.base.Method`` (or family) registered by its own module."""

from mcem_jax.methods.baselines import (ars, cem, evosax_strategies,  # noqa: F401
                                        finite_differences, gradients)
