"""Shared scenarios and the CVaR over them: policies compared on the same models (docs/design.md,
"Shared scenarios"; docs/robustness.md).

A *scenario* is one model of the environment with its random numbers: its drawn parameters
(:mod:`mcem_jax.core.randomize`), its start and its noise, all from one key. With
``[env.randomize] scenarios = K`` each iteration draws ``K`` scenario keys, and

- an EM method's ``m`` rollouts are ``K`` groups, rollout ``i`` flying scenario ``i mod K``
  with its own exploration (common random numbers: within a group, two rollouts differ only
  by their exploration, as PEGASUS compares policies, Ng & Jordan 2000);
- a gradient method's rollouts are ``K`` groups too, each return less the mean of the others
  of its group (a baseline per group);
- a black-box candidate flies all ``K``, its fitness their mean or their CVaR.

``fixed = true`` keeps one set of ``K`` for the whole run, drawn from ``seed`` (PEGASUS's
transformation: the objective becomes a deterministic function of the parameters).

``cvar = eps`` (``algo.cvar``, ``0 < eps <= 1``) learns from the worst ``ceil(eps K)``
scenarios (EPOpt, Rajeswaran et al. 2017): a candidate's fitness is the mean of its worst
``ceil(eps K)`` returns, an EM iteration keeps the groups of the worst ``ceil(eps K)`` scenarios
(by the group's mean score); without scenarios, every rollout is its own scenario, and the
worst ``ceil(eps m)`` rollouts are kept (EPOpt's sorting rule).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mcem_jax.core.normalize import split
from mcem_jax.core.randomize import Randomized

SCENARIO_TAG = 0x7363656E   # "scen": the tag folded into an iteration's key for its scenarios


def of(env_params) -> Randomized | None:
    """The :class:`~mcem_jax.core.randomize.Randomized` inside ``env_params`` (a normaliser
    unwrapped), or ``None``."""
    params = split(env_params)[1]
    return params if isinstance(params, Randomized) else None


def count(env_params) -> int:
    """``K``, the scenarios an iteration shares (static; 0: a model per rollout)."""
    r = of(env_params)
    return 0 if r is None else r.scenarios


def has_cvar(env_params) -> bool:
    """Whether an objective's CVaR level is set (static: ``algo.cvar`` given)."""
    r = of(env_params)
    return r is not None and r.cvar is not None


def cvar_level(env_params, dtype=jnp.float32):
    """The CVaR level ``eps`` (traced; 1, the mean, without one)."""
    return jnp.asarray(of(env_params).cvar if has_cvar(env_params) else 1.0, dtype)


def keys(key, env_params):
    """The ``K`` scenario keys of the iteration whose key is ``key``: ``split(fold_in(key,
    SCENARIO_TAG), K)``, or with ``fixed`` ``split(fold_in(key(seed), SCENARIO_TAG), K)``, the
    same every iteration."""
    r = of(env_params)
    base = (jax.random.key(jnp.asarray(r.seed, jnp.uint32), impl=jax.random.key_impl(key))
            if r.fixed else key)                  # the run's generator (train.prng) either way
    return jax.random.split(jax.random.fold_in(base, SCENARIO_TAG), r.scenarios)


def groups(m: int, K: int):
    """Rollout ``i``'s scenario, ``i mod K`` ``(m,)``: the groups differ in size by at most 1."""
    return jnp.arange(m, dtype=jnp.int32) % K


def tail_size(eps, n):
    """``ceil(eps n)``, at least 1: the scenarios a CVaR at level ``eps`` of ``n`` averages (a
    product within ``1e-4`` above a whole number is that number: float rounding)."""
    return jnp.maximum(jnp.ceil(eps * n - 1e-4), 1)


def worst(values, eps, valid=None):
    """``(n,)`` mask of the ``ceil(eps n_valid)`` smallest ``values`` among ``valid`` (ties to
    the first; at least one): the tail a CVaR at level ``eps`` averages."""
    n = values.shape[0]
    valid = jnp.ones((n,), bool) if valid is None else valid
    v = jnp.where(valid, values, jnp.inf)
    order = jnp.argsort(v, stable=True)
    rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    return valid & (rank < tail_size(eps, jnp.sum(valid)))


def group_means(values, group, K: int, usable):
    """The mean of ``values`` ``(m, C)`` over each group's usable rollouts ``(K, C)``, and the
    groups' counts of them ``(K,)``."""
    w = jax.nn.one_hot(group, K, dtype=values.dtype) * usable[:, None]
    n = jnp.sum(w, 0)
    total = w.T @ jnp.where(usable[:, None], values, 0.0)
    return total / jnp.maximum(n, 1.0)[:, None], n


def worst_groups(s, group, K: int, usable, eps):
    """The rollouts a CVaR at level ``eps`` keeps ``(m,)``, from their scores ``s`` ``(m,)``:
    those of the worst ``ceil(eps K)`` groups by their mean score over usable rollouts, a
    group with a rollout that is not usable (a model the exploration breaks) the worst of all;
    ``K = 0``: the worst ``ceil(eps m)`` usable rollouts (EPOpt's sorting rule)."""
    if not K:
        return worst(s, eps, usable)
    mean = group_means(s[:, None], group, K, usable)[0][:, 0]               # (K,)
    broken = jnp.zeros((K,), bool).at[group].max(~usable)
    return usable & worst(jnp.where(broken, -jnp.inf, mean), eps)[group]


def cvar(values, eps, axis: int = -1):
    """The CVaR at level ``eps`` of ``values`` along ``axis``: the mean of the worst
    ``ceil(eps n)`` (``eps = 1``: the mean). A NaN counts as worst."""
    v = jnp.moveaxis(values, axis, -1)
    bad = jnp.isnan(v)
    v = jnp.where(bad, -jnp.inf, v)
    n = v.shape[-1]
    k = tail_size(eps, n)
    s = jnp.sort(v, axis=-1)
    take = jnp.arange(n) < k
    total = jnp.sum(jnp.where(take, s, 0.0), -1)
    return jnp.where(jnp.any(bad, -1), jnp.nan, total / k)


def cycled(scenario_keys, n: int):
    """``n`` rollouts' scenario keys, cycling through the ``K`` given (rollout ``r`` flies
    scenario ``r mod K``)."""
    return scenario_keys[groups(n, scenario_keys.shape[0])]
