"""One iteration of a method against a flyer, written once (docs/design.md, "One driver").

A method that learns from rollouts flown elsewhere has ``ask``/``tell`` (and, with a line
search, ``ask_line``/``tell_line``: :class:`mcem_jax.core.base.Algorithm`). An iteration is

    plan = ask(state, key)          -> the flyer flies it -> results
    told, metrics = tell(state, plan, results)
    line = ask_line(state, told, key) -> the flyer evaluates its points -> returns, steps
    next, extra = tell_line(state, told, line, returns)

The line search is a second plan of the same protocol. The steps after each plan are
:func:`tell_rollouts` and :func:`tell_returns`; :func:`iterate` runs them against a
:class:`Flyer` that answers at once (gymnasium's vector environment), and a session
(:mod:`mcem_jax.experiments.session`) runs the same two with a file between each plan and
what it earned, so their metrics are those of the compiled update: counts include the line
search (:func:`line_metrics`), ``step_norm`` is the step taken.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.base import Algorithm, LinePlan, Method, Metrics, Plan, Reducer, Results, Step
from mcem_jax.core.normalize import (Normalized, NormState, ObsNorm, batch_moments, moments_reducer,
                                     numpy_normalizer)
from mcem_jax.core.rollout import evaluate, rollouts
from mcem_jax.core.statistics import reduce_steps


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


def jitted(alg: Algorithm) -> Algorithm:
    """``alg`` with ``ask``, ``tell`` and the line search's two each ``jax.jit``-ed (the steps a
    loop over rollouts flown outside JAX calls one at a time)."""
    jit = lambda f: None if f is None else jax.jit(f)
    return alg._replace(ask=jit(alg.ask), tell=jit(alg.tell), ask_line=jit(alg.ask_line),
                        tell_line=jit(alg.tell_line))


def tell_rollouts(alg: Algorithm, state, plan: Plan, results: Results, key, hparams):
    """The step after a plan is flown: ``(told, metrics dict, line plan or None)``. ``told``
    is the state after ``tell``; with a line search (``alg.ask_line``) the iteration goes on
    with the line plan's points (:func:`tell_returns`), else ``told`` is the next state."""
    told, metrics = alg.tell(state, plan, results, hparams)
    line = None if alg.ask_line is None else alg.ask_line(state, told, key, hparams)
    return told, metrics.as_dict(), line


def tell_returns(alg: Algorithm, state, told, line: LinePlan, returns, env_steps, metrics: dict,
                 hparams):
    """The step after a line plan's points are evaluated (``returns``, their ``env_steps``):
    ``(next state, metrics)``, the line search's counted in (:func:`line_metrics`).
    ``env_steps=None`` counts each rollout the line search used at ``line.steps`` steps (a
    results file gives mean returns only)."""
    told, extra = alg.tell_line(state, told, line, jnp.asarray(returns), hparams)
    if env_steps is None:
        env_steps = int(extra["ls_rollouts"]) * int(line.steps)
    return told, line_metrics(metrics, extra, env_steps, state.theta, told.theta)


def iterate(alg: Algorithm, state, key, hparams, flyer: Flyer):
    """``(next state, metrics dict)`` of one iteration from ``state`` with the update key
    ``key``: ``ask``, :func:`tell_rollouts`, and with a line search :func:`tell_returns`, each
    plan flown by ``flyer``; a session runs the same steps with a file between each plan and
    what it earned. Equal to ``alg.update(state, key, hparams)`` when ``flyer`` flies as the
    compiled rollouts do (tested for every method, with a line search too)."""
    plan = alg.ask(state, key, hparams)
    told, metrics, line = tell_rollouts(alg, state, plan, flyer.fly(plan, hparams), key, hparams)
    if line is None:
        return told, metrics
    returns, steps = flyer.returns(line, hparams)
    return tell_returns(alg, state, told, line, returns, steps, metrics, hparams)


def host_seed(key) -> int:
    """A seed for a simulator outside JAX (gymnasium's ``reset(seed=)``) from a key."""
    return int(jax.random.randint(key, (), 0, 2 ** 31 - 1))


class ExternalFlyer:
    """The flyer of an environment that runs outside JAX (``Env.external``, e.g. a gymnasium
    vector environment), here: each plan flown with the seed of its first rollout's key, each
    line search point with its own key's; ``workers`` processes (or threads) step the copies
    (``None``: ``env.workers``). :class:`mcem_jax.training.flights.RayFlyer` flies the same
    numbers on a Ray cluster."""

    def __init__(self, env, policy, workers: int | None = None):
        self.ext, self.workers = env.external, workers
        self._act = self.acting(policy)

    @staticmethod
    def acting(policy):
        """``act(norm) -> f(params (m, d), obs (m, n)) -> u (m, a)``: the policy on every
        row at once, on observations normalised by ``norm`` (``(shift, scale)``) if given."""
        act = jax.jit(jax.vmap(policy.apply))

        def with_norm(norm):
            if norm is None:
                return act
            seen = numpy_normalizer(*norm)
            return lambda params, obs: act(params, seen(obs).astype(np.float32))

        return with_norm

    def close(self) -> None:
        """Stop what flies the rollouts (worker processes, actors)."""
        close = getattr(self.ext, "close", None)
        if callable(close):
            close()

    def evaluate(self, theta, n: int, T: int, key, hparams, norm=None):
        """``(mean return, steps)`` of ``n`` rollouts of ``T`` steps of ``theta``."""
        return self.ext.flown(self._act(norm), theta, n, T, host_seed(key), hparams.env,
                              self.workers)

    @staticmethod
    def results(plan: Plan, rewards, mask, obs) -> Results:
        return Results(jnp.asarray(rewards, plan.theta.dtype), jnp.asarray(mask),
                       obs=jnp.asarray(obs, plan.theta.dtype))

    def fly(self, plan: Plan, hparams) -> Results:
        rewards, mask, _, obs = self.ext.fly(self._act(plan.norm), plan.parameters(),
                                             plan.horizons, int(plan.steps),
                                             host_seed(plan.keys[0]), hparams.env, self.workers)
        return self.results(plan, rewards, mask, obs)

    def returns(self, line: LinePlan, hparams):
        got = [self.evaluate(p, int(line.rollouts), int(line.steps), k, hparams, line.norm)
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
                      rollout_axis=rollout_axis, scenario=plan.scenario_keys)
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


# ---------------------------------------------------------------------------------------------
# Observation normalisation for any method with ask/tell (mcem_jax.core.normalize)

class Recorded(NamedTuple):
    """A rollout as an outside flyer reports it: rewards ``(T, K)``, mask ``(T,)``, and
    whether every counted reward and next observation was finite."""

    rewards: jax.Array
    mask: jax.Array
    finite: jax.Array


def recorder(T: int, K: int, dtype) -> Reducer:
    """A rollout's per-step rewards and mask, as :class:`Results` holds them (``O(T K)``)."""

    def init():
        return Recorded(jnp.zeros((T, K), dtype), jnp.zeros((T,), bool), jnp.ones((), bool))

    def step(acc: Recorded, s: Step):
        t = jnp.minimum(s.t, T - 1)            # blocks may pad past T: those steps are masked
        finite = jnp.all(jnp.isfinite(s.reward)) & s.obs_finite
        return Recorded(acc.rewards.at[t].set(jnp.where(s.mask, s.reward, acc.rewards[t])),
                        acc.mask.at[t].set(acc.mask[t] | s.mask),
                        acc.finite & jnp.where(s.mask, finite, True))

    return Reducer(init, step)


def both(a: Reducer, b: Reducer) -> Reducer:
    """Two reducers over the same steps: ``(a's output, b's output)``."""
    return Reducer(lambda: (a.init(), b.init()),
                   lambda c, s: (a.step(c[0], s), b.step(c[1], s)),
                   lambda c: (a.done(c[0]), b.done(c[1])))


def with_normalizer(env, policy, alg: Algorithm) -> Algorithm:
    """``alg`` learning on normalised observations (ARS V2's state normalisation, for any
    method with ``ask``/``tell``; :mod:`mcem_jax.core.normalize`).

    The state is a :class:`~mcem_jax.core.normalize.NormState` (the method's, and the statistics).
    ``ask`` is the method's plan with ``norm = (shift, scale)``; ``tell`` is the method's tell
    and the statistics merged with the observations of the told rollouts' counted steps
    (``Results.obs``, required). ``update`` is ``tell(ask())`` with the plan flown here by the
    compiled loop (:func:`fly_plan`), its line search (if any) evaluated under the same
    normaliser, so a session, gymnasium and the compiled loop run one sequence."""
    if alg.ask is None or alg.tell is None:
        raise ValueError("algo.normalize_obs needs a method with ask/tell (it learns the "
                         "statistics from the rollouts told)")
    n, K = env.obs_size, env.num_rewards

    def init(theta0) -> NormState:
        inner = alg.init(theta0)
        return NormState(inner, ObsNorm.empty(n, jnp.result_type(inner.theta)))

    def ask(state: NormState, key, hp) -> Plan:
        return alg.ask(state.inner, key, hp)._replace(norm=state.obs.shift_scale())

    def merged(state: NormState, per_rollout) -> ObsNorm:
        return state.obs.merge(batch_moments(per_rollout))

    def tell(state: NormState, plan: Plan, results: Results, hp):
        if results.obs is None:
            raise ValueError("algo.normalize_obs: the results must carry the observations "
                             "each action was taken from (Results.obs, (m, T, n))")
        inner, metrics = alg.tell(state.inner, plan, results, hp)
        dtype = jnp.result_type(state.theta)
        seen = reduce_steps(moments_reducer(state.obs.mean), plan.eps, plan.horizons, results,
                            dtype)
        return NormState(inner, merged(state, seen)), metrics

    def ask_line(state: NormState, told: NormState, key, hp) -> LinePlan:
        return alg.ask_line(state.inner, told.inner, key, hp)._replace(
            norm=state.obs.shift_scale())

    def tell_line(state: NormState, told: NormState, line: LinePlan, returns, hp):
        inner, extra = alg.tell_line(state.inner, told.inner, line, returns, hp)
        return told._replace(inner=inner), extra

    def update(state: NormState, key, hp):
        plan = ask(state, key, hp)
        flown = Normalized(hp.env, *plan.norm)
        dtype = jnp.result_type(state.theta)
        rec, seen = fly_plan(env, policy, plan, both(recorder(int(plan.steps), K, dtype),
                                                    moments_reducer(state.obs.mean)), flown)
        inner, metrics = alg.tell(state.inner, plan, Results(rec.rewards, rec.mask,
                                                             ~rec.finite), hp)
        told = NormState(inner, merged(state, seen))
        if alg.ask_line is None:
            return told, metrics
        line = ask_line(state, told, key, hp)
        value = lambda p, k: evaluate(env, policy, p, k, flown, n=line.rollouts, T=line.steps,
                                      scenario=line.scenario_keys)
        R, stats = jax.vmap(value)(line.points, line.keys)
        told, extra = tell_line(state, told, line, R, hp)
        out = line_metrics(metrics.as_dict(), extra, jnp.sum(stats.steps), state.theta,
                           told.theta)
        base = {f: out.pop(f) for f in Metrics._fields if f != "extra"}
        return told, Metrics(**base, extra=out)

    return Algorithm(init, update, alg.config, ask=ask, tell=tell,
                     ask_line=None if alg.ask_line is None else ask_line,
                     tell_line=None if alg.tell_line is None else tell_line)


def normalizing(method: Method) -> Method:
    """``method`` with its observations normalised (``[algo] normalize_obs = true``): the
    same options and name, its ``make`` wrapped by :func:`with_normalizer`."""
    make = method.make

    def make_normalized(env, policy, config):
        return with_normalizer(env, policy, make(env, policy, config))

    return dataclasses.replace(method, make=make_normalized,
                               doc=f"{method.doc} (observations normalised)")
