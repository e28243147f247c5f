"""The value of the policy over a plane of parameters, and learning paths across it.

``J(theta)`` is the evaluation the learning curves use (mean undiscounted
return of ``n`` rollouts of ``T`` steps without exploration, dynamics noise
on), computed for every point of a grid over two entries of ``theta`` (the
others held at ``policy.theta0``) as one compiled batch: a ``vmap`` over
grid points, chunked by ``lax.map`` so that a large grid does not need all
of its rollouts in memory at once. Thesis figs 3.9-3.10.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.rollout import evaluate
from mcem_jax.experiments.config import Landscape
from mcem_jax.training import resources
from mcem_jax.training.loop import train_batch
from mcem_jax.training.run import Run


def value_grid(run: Run, spec: Landscape, key, *, batch_size: int = 2048):
    """``(xs, ys, V)`` with ``V[a, b] = J(theta)`` at ``theta[i] = xs[a], theta[j] = ys[b]``."""
    i, j = spec.params
    xs = np.linspace(*spec.x, spec.grid[0])
    ys = np.linspace(*spec.y, spec.grid[1])
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    thetas = np.broadcast_to(run.theta0, X.shape + run.theta0.shape).copy()
    thetas[..., i], thetas[..., j] = X, Y
    flat = jnp.asarray(thetas.reshape(-1, run.theta0.size), jnp.result_type(float))
    keys = jax.random.split(key, flat.shape[0])
    env_params = jax.tree.map(jnp.asarray, run.hparams.env)

    @jax.jit
    def grid(flat, keys, env_params):
        one = lambda a: evaluate(run.env, run.policy, a[0], a[1], env_params, n=spec.rollouts,
                                 T=spec.steps)[0]
        return jax.lax.map(one, (flat, keys), batch_size=batch_size)

    grid = resources.compile_checked(
        grid, (flat, keys, env_params), f"[{run.name}] J(theta) on the landscape grid",
        f"landscape.rollouts ({spec.rollouts})")
    return xs, ys, np.asarray(grid(flat, keys, env_params)).reshape(X.shape)


def start_runs(run: Run, spec: Landscape) -> list[Run]:
    """``run`` once per start of ``spec.starts`` (named ``<name>/start<k>``)."""
    return [dataclasses.replace(run, name=f"{run.name}/start{k}",
                                label=f"{run.label}, from {list(start)}",
                                theta0=np.asarray(start, np.float64))
            for k, start in enumerate(spec.starts)]


def paths(run: Run, spec: Landscape, progress: bool = False, devices=None):
    """Train ``run`` from each start, all starts as one compiled program (``theta0`` is traced):
    ``[(start_run, result)]``, ``result`` as :func:`mcem_jax.training.loop.train`."""
    runs = start_runs(run, spec)
    return list(zip(runs, train_batch(runs, progress=progress, devices=devices)))
