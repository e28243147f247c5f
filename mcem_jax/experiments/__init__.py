"""Floor 4, experiments and their files: configs and names, sweeps and their store, sessions
(rollouts flown elsewhere), test sets, landscapes, export, tracking, records and plots.
Imports the floors below (core, methods, training), never :mod:`mcem_jax.cli`.
"""
