"""One iteration of a method against a flyer, written once (docs/design.md, "One driver").

A method that learns from rollouts flown elsewhere has ``ask``/``tell`` (and, with a line
search, ``ask_line``/``tell_line``: :class:`mcem_jax.base.Algorithm`). An iteration is

    plan = ask(state, key)          -> the flyer flies it -> results
    told, metrics = tell(state, plan, results)
    line = ask_line(state, told, key) -> the flyer evaluates its points -> returns, steps
    next, extra = tell_line(state, told, line, returns)

The line search is a second plan of the same protocol. :func:`iterate` runs the sequence
against a :class:`Flyer` that answers at once (gymnasium's vector environment); a session
(:mod:`mcem_jax.session`) runs the same steps with a file between each ask and its tell, and
both report the line search through :func:`line_metrics`, so their metrics are those of the
compiled update: counts include the line search, ``step_norm`` is the step taken.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp

from mcem_jax.base import Algorithm, LinePlan, Plan, Reducer, Results
from mcem_jax.rollout import rollouts
from mcem_jax.statistics import reduce_steps


class Flyer(Protocol):
    """Flies what a method asks for: a plan's exploring rollouts, and a line plan's points."""

    def fly(self, plan: Plan, hparams) -> Results:
        """The rewards (and mask) the plan's rollouts earned."""

    def returns(self, line: LinePlan, hparams) -> tuple[Any, Any]:
        """``(R (J + 1,), env_steps)``: each point's mean undiscounted return over
        ``line.rollouts`` rollouts of ``line.steps`` steps, and the steps they took."""


def line_metrics(metrics: dict, extra: dict, env_steps, theta_k, theta_next) -> dict:
    """An iteration's metrics once its line search is told: ``tell_line``'s own (``extra``),
    its rollouts and ``env_steps`` added to the counts, and ``step_norm = ||theta_{k+1} -
    theta_k||``, the step taken (the EM step's is ``em_step_norm``)."""
    out = dict(metrics, **extra)
    out["rollouts"] = metrics["rollouts"] + extra["ls_rollouts"]
    out["env_steps"] = metrics["env_steps"] + env_steps
    out["step_norm"] = jnp.linalg.norm(jnp.asarray(theta_next) - jnp.asarray(theta_k))
    return out


def iterate(alg: Algorithm, state, key, hparams, flyer: Flyer):
    """``(next state, metrics dict)`` of one iteration from ``state`` with the update key
    ``key``: equal to ``alg.update(state, key, hparams)`` when ``flyer`` flies as the compiled
    rollouts do (tested for every method, with a line search too)."""
    plan = alg.ask(state, key, hparams)
    told, metrics = alg.tell(state, plan, flyer.fly(plan, hparams), hparams)
    metrics = metrics.as_dict()
    if alg.ask_line is None:
        return told, metrics
    line = alg.ask_line(state, told, key, hparams)
    returns, steps = flyer.returns(line, hparams)
    told, extra = alg.tell_line(state, told, line, jnp.asarray(returns), hparams)
    return told, line_metrics(metrics, extra, steps, state.theta, told.theta)


def host_seed(key) -> int:
    """A seed for a simulator outside JAX (gymnasium's ``reset(seed=)``) from a key."""
    return int(jax.random.randint(key, (), 0, 2 ** 31 - 1))


class ExternalFlyer:
    """The flyer of an environment that runs outside JAX (``Env.external``, e.g. a gymnasium
    vector environment): each plan flown with the seed of its first rollout's key, each line
    search point with its own key's."""

    def __init__(self, env, policy):
        self.ext = env.external
        self.act = jax.jit(jax.vmap(policy.apply))

    def evaluate(self, theta, n: int, T: int, key, hparams):
        """``(mean return, steps)`` of ``n`` rollouts of ``T`` steps of ``theta``."""
        return self.ext.flown(self.act, theta, n, T, host_seed(key), hparams.env)

    def fly(self, plan: Plan, hparams) -> Results:
        rewards, mask, _ = self.ext.fly(self.act, plan.parameters(), plan.horizons,
                                        int(plan.steps), host_seed(plan.keys[0]), hparams.env)
        return Results(jnp.asarray(rewards, plan.theta.dtype), jnp.asarray(mask))

    def returns(self, line: LinePlan, hparams):
        got = [self.evaluate(p, int(line.rollouts), int(line.steps), k, hparams)
               for p, k in zip(line.points, line.keys)]
        return [r for r, _ in got], sum(s for _, s in got)


def fly_plan(env, policy, plan: Plan, reducer: Reducer, env_params,
             rollout_axis: str = "first"):
    """A plan's rollouts flown by the compiled rollout loop, each step folded into ``reducer``:
    rollout ``i`` flies ``theta + eps[i, t]`` (``eps[i, 0]`` throughout when the plan has one
    draw per rollout) for steps ``t <= horizons[i]`` with ``keys[i]``; the reducer's outputs,
    stacked over the rollouts. Memory does not grow with the horizon beyond the plan's own
    ``eps``."""
    out, _ = rollouts(env, policy, plan.theta, jnp.zeros_like(plan.theta), plan.horizons,
                      plan.keys, env_params, reducer, T_max=int(plan.steps), eps=plan.eps,
                      rollout_axis=rollout_axis)
    return out


def from_ask_tell(env, policy, config, *, init, ask, reducer, tell) -> Algorithm:
    """A method written as ``ask``, a reducer and ``tell`` (docs/own_problem.md), made whole.

    ``init(theta0) -> state``; ``ask(state, key, hp) -> Plan``; ``reducer(state, hp) ->
    Reducer`` (what a rollout is folded into, step by step); ``tell(state, plan, reduced, hp)
    -> (state, Metrics)`` with ``reduced`` the reducer's outputs stacked over the plan's
    rollouts. Derived here, once:

        update(state, key, hp) = tell(state, plan, fly_plan(plan, reducer)),  plan = ask(...)
        tell on results        = tell(state, plan, reduce_steps(reducer, results))

    so the compiled rollouts (``run``, ``sweep``) and rollouts flown elsewhere (a session,
    gymnasium) reduce by the same function and give one number."""

    def update(state, key, hp):
        plan = ask(state, key, hp)
        return tell(state, plan, fly_plan(env, policy, plan, reducer(state, hp), hp.env), hp)

    def tell_results(state, plan: Plan, results: Results, hp):
        reduced = reduce_steps(reducer(state, hp), plan.eps, plan.horizons, results,
                               plan.theta.dtype)
        return tell(state, plan, reduced, hp)

    return Algorithm(init, update, config, ask=ask, tell=tell_results, reducer=reducer)
