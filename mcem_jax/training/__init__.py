"""Floor 3, the machinery of training on the host: a run (:mod:`.run`), the training loop
(:mod:`.loop`), the driver, budgets, checkpoints, signals, resource checks, the program cache,
whole-or-nothing files and several processes. Imports :mod:`mcem_jax.core` and
:mod:`mcem_jax.methods` only.
"""
