"""The black-box methods' one skeleton: draw candidates, fly each once, refit.

CEM, evosax's strategies and finite differences (and a black-box method of one's own) write
two functions and get ``ask``, ``tell`` and ``update`` from :func:`make_black_box`:

``propose(state, key, hp) -> Proposal``
    the ``K`` candidates to fly (``cands``, ``(K, d)``), the same as offsets from ``theta``
    (``offsets``, which the plan carries: candidate ``i`` is ``theta + offsets[i]``), the
    rollouts' keys (``(K,)``, or one key every candidate shares: common random numbers) and
    what the refit needs of the draw (``aux``);
``refit(state, plan, aux, got, hp) -> (state, Metrics)``
    the next state from the candidates' returns ``got``
    (:class:`mcem_jax.core.statistics.StepReturns`: ``ret``, ``good``, ``steps``).

``update(state, key, hp)`` is ``refit(fly(propose))``, with the candidates flown here; ``tell``
takes the same refit on rollouts flown elsewhere, drawing ``aux`` again from the plan's key
(the same draw, so ``tell(ask(key), <its rollouts>) == update(key)``).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.base import Algorithm, Plan, Results
from mcem_jax.core.randomize import models
from mcem_jax.core.rollout import candidates
from mcem_jax.core.statistics import returns_from_steps, returns_of


class Proposal(NamedTuple):
    offsets: jax.Array      # (K, d): candidate i is theta + offsets[i]
    cands: jax.Array        # (K, d): the candidates as flown
    keys: jax.Array         # (K,) typed keys, or one key all candidates share
    aux: Any = None         # what the refit reads of the draw


def per_parameter(value, theta):
    """A number or one per parameter (``algo.sigma``) as ``theta``'s shape and dtype."""
    return jnp.broadcast_to(jnp.asarray(value, theta.dtype), theta.shape)


def make_black_box(env, policy, config, steps: int, init: Callable,
                   propose: Callable[..., Proposal], refit: Callable) -> Algorithm:
    """The :class:`~mcem_jax.core.base.Algorithm` of a black-box method (the module docstring):
    each candidate flown once, without exploration, for ``steps`` steps."""

    def plan_of(state, p: Proposal, key, hp) -> Plan:
        K = p.offsets.shape[0]
        keys = p.keys if p.keys.ndim else jnp.broadcast_to(p.keys, (K,))
        return Plan.of_candidates(state.iteration, state.theta, p.offsets, keys, steps, key,
                                  models(keys, hp.env))

    def ask(state, key, hp) -> Plan:
        return plan_of(state, propose(state, key, hp), key, hp)

    def tell(state, plan: Plan, results: Results, hp):
        aux = propose(state, plan.key, hp).aux
        return refit(state, plan, aux, returns_from_steps(results, plan.horizons), hp)

    def update(state, key, hp):
        p = propose(state, key, hp)
        stats = candidates(env, policy, p.cands, p.keys, hp.env, T=steps)
        return refit(state, plan_of(state, p, key, hp), p.aux, returns_of(stats), hp)

    return Algorithm(init, update, config, ask=ask, tell=tell)
