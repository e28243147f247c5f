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

from mcem_jax.core import scenarios
from mcem_jax.core.base import Algorithm, Plan, Results
from mcem_jax.core.randomize import models
from mcem_jax.core.rollout import candidates
from mcem_jax.core.statistics import StepReturns, returns_from_steps, returns_of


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
    each candidate flown once, without exploration, for ``steps`` steps; with ``K`` shared
    scenarios (``env.randomize.scenarios``) each candidate flies all ``K``, and the refit sees
    their mean return, or their CVaR with ``algo.cvar`` (:func:`per_candidate`)."""

    def plan_of(state, p: Proposal, key, hp) -> Plan:
        K = p.offsets.shape[0]
        keys = p.keys if p.keys.ndim else jnp.broadcast_to(p.keys, (K,))
        return Plan.of_candidates(state.iteration, state.theta, p.offsets, keys, steps, key,
                                  models(keys, hp.env))

    def flown(state, p: Proposal, key, hp) -> Plan:
        """The plan to fly: the candidates', or with ``K`` scenarios candidate ``c`` on scenario
        ``s`` as row ``c K + s``, with the scenario's key (every candidate on one scenario
        shares its start, model and noise)."""
        K = scenarios.count(hp.env)
        if not K:
            return plan_of(state, p, key, hp)
        m = p.offsets.shape[0]
        shared = scenarios.keys(key, hp.env)
        keys = jnp.tile(shared, m)
        return Plan.of_candidates(state.iteration, state.theta, jnp.repeat(p.offsets, K, 0),
                                  keys, steps, key, models(keys, hp.env),
                                  scenario=jnp.tile(jnp.arange(K, dtype=jnp.int32), m))

    def told(state, p: Proposal, plan: Plan, got, hp):
        """The refit on the candidates' returns (their scenarios' combined)."""
        K = scenarios.count(hp.env)
        if not K:
            if scenarios.has_cvar(hp.env):
                raise ValueError("algo.cvar needs env.randomize.scenarios for a black-box "
                                 "method (a candidate flies one model)")
            return refit(state, plan, p.aux, got, hp)
        state, metrics = refit(state, _every(plan, K), p.aux, per_candidate(got, K, hp.env), hp)
        return state, metrics._replace(rollouts=jnp.asarray(plan.horizons.shape[0], jnp.int32))

    def ask(state, key, hp) -> Plan:
        return flown(state, propose(state, key, hp), key, hp)

    def tell(state, plan: Plan, results: Results, hp):
        p = propose(state, plan.key, hp)
        return told(state, p, plan, returns_from_steps(results, plan.horizons), hp)

    def update(state, key, hp):
        p = propose(state, key, hp)
        plan = flown(state, p, key, hp)
        K = scenarios.count(hp.env)
        stats = candidates(env, policy, jnp.repeat(p.cands, K, 0) if K else p.cands,
                           plan.keys if K else p.keys, hp.env, T=steps)
        return told(state, p, plan, returns_of(stats), hp)

    return Algorithm(init, update, config, ask=ask, tell=tell)


def _every(plan: Plan, K: int) -> Plan:
    """A flown plan's rows ``0, K, 2K, ...``: one per candidate (the refit's plan)."""
    take = lambda x: None if x is None else jax.tree.map(lambda a: a[::K], x)
    return plan._replace(horizons=plan.horizons[::K], eps=plan.eps[::K], keys=plan.keys[::K],
                         models=take(plan.models), scenario=take(plan.scenario))


def per_candidate(got: StepReturns, K: int, env_params) -> StepReturns:
    """Candidate ``c``'s rows ``c K .. c K + K - 1`` as one: its return the mean over its ``K``
    scenarios, or their CVaR at ``algo.cvar`` (:func:`mcem_jax.core.scenarios.cvar`); usable
    when every one is; its steps summed."""
    ret = got.ret.reshape(-1, K)
    good = jnp.all(got.good.reshape(-1, K), -1)
    value = (scenarios.cvar(ret, scenarios.cvar_level(env_params, ret.dtype))
             if scenarios.has_cvar(env_params) else jnp.mean(ret, -1))
    return StepReturns(None, None, jnp.where(good, value, 0.0),
                       jnp.sum(got.steps.reshape(-1, K), -1), good)
