"""The module paths from before the package was laid out by layers (2026-12-22), kept working.

``import mcem_jax.train`` (or ``from mcem_jax.rollout import rollouts``) gives the module at its
new path itself (``mcem_jax.training.loop``), not a copy: its functions, its monkeypatched
names and its registrations are the one module's. ``docs/design.md`` ("Layers") has the new
layout; :data:`MOVED` is the whole record of the move.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys

# old path -> new path, both under mcem_jax
MOVED = {
    "base": "core.base",
    "environment": "core.environment",
    "policies": "core.policies",
    "prng": "core.prng",
    "horizons": "core.horizons",
    "statistics": "core.statistics",
    "randomize": "core.randomize",
    "normalize": "core.normalize",
    "rollout": "core.rollout",
    "driver": "training.driver",
    "budget": "training.budget",
    "checkpoint": "training.checkpoint",
    "signals": "training.signals",
    "resources": "training.resources",
    "cache": "training.cache",
    "distributed": "training.distributed",
    "files": "training.files",
    "config": "experiments.config",
    "registry": "experiments.registry",
    "sweep": "experiments.sweep",
    "store": "experiments.store",
    "session": "experiments.session",
    "testset": "experiments.testset",
    "landscape": "experiments.landscape",
    "export": "experiments.export",
    "tracking": "experiments.tracking",
    "records": "experiments.records",
    "plots": "experiments.plots",
    "numpy_controller": "experiments.numpy_controller",
    "evaluation": "experiments.evaluation",
    "train": "training.loop",
    "experiment": "training.run",
    "algorithms.em": "methods.em",
    "algorithms": "methods",
    "accel": "methods.accel",
    "baselines": "methods.baselines",
}


def new_path(name: str) -> str | None:
    """``name``'s path in the layout by layers, if it is an old one (a moved package's modules
    included: ``mcem_jax.accel.elite`` -> ``mcem_jax.methods.accel.elite``), else ``None``."""
    if not name.startswith("mcem_jax."):
        return None
    old = name[len("mcem_jax."):]
    for k in sorted(MOVED, key=len, reverse=True):
        if old == k or old.startswith(k + "."):
            return "mcem_jax." + MOVED[k] + old[len(k):]
    return None


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old path first (before the file finder, which would load a second copy of a
    moved module's file under its old name) and loads it as the module at its new path."""

    def find_spec(self, name, path=None, target=None):
        return None if new_path(name) is None else importlib.util.spec_from_loader(name, self)

    def create_module(self, spec):
        return importlib.import_module(new_path(spec.name))

    def exec_module(self, module):
        pass                                  # the module at its new path is already run


def install() -> None:
    """Puts the finder first on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.insert(0, _Alias())
