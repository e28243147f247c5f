"""Acceleration 2: line search along the EM step (thesis §2.4.2, eq 2.25, table 2.5).

With ``D = theta_EM - theta_k``, evaluate ``R(j) = J_n(theta_k + j D)`` for
``j = 0, 1, 2, ...``, each the mean undiscounted return of ``n`` rollouts
without exploration, and stop at the first ``j`` with ``R(j) <= R(j-1)``;
the result is the best point seen, ``theta_k + (j-1) D`` (``theta_k`` itself
when the EM step does not improve), or ``theta_k + J D`` at the cap ``J``.

Two forms pick the same multiple ``j*`` (evaluation ``j`` always uses the
key ``fold_in(key, j)``, so both see the same ``R(j)``):

* ``"sequential"`` (the thesis's): a ``lax.while_loop`` that evaluates one
  multiple at a time and stops early; it uses ``n * (j* + 2)`` rollouts, or
  ``n * (J + 1)`` when it reaches the cap;
* ``"batch"``: all of ``j = 0..J`` as one vmapped batch, then the first
  local maximum: ``n * (J + 1)`` rollouts, one dispatch, no loop.

By its own evaluation the result is never worse than the start:
``R(j*) >= R(0)``. Under ``vmap`` (seeds, sweeps) the sequential loop runs
until its last member stops, so the compute is the batch's maximum; the
rollouts each member reports are its own.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.methods.accel.base import EStep, Transform

MODES = ("off", "sequential", "batch")


class LineSearchResult(NamedTuple):
    theta: jax.Array        # theta_k + j* D
    multiple: jax.Array     # j*
    value: jax.Array        # R(j*), its own evaluation
    start_value: jax.Array  # R(0)
    evaluations: jax.Array  # number of multiples evaluated
    steps: jax.Array        # environment steps used


def first_local_max(values):
    """``j*``: the end of the leading run of improvements ``R(j) > R(j-1)`` in ``values``
    (``R(0) .. R(J)``), the multiple both forms take."""
    improved = values[1:] > values[:-1]                            # R(j) > R(j-1), j = 1..J
    return jnp.sum(jnp.cumprod(improved.astype(jnp.int32)))


def line_search(evaluate: Callable, theta, direction, key, *, max_multiple: int,
                mode: str = "sequential") -> LineSearchResult:
    """Search ``theta + j * direction``, ``j = 0..max_multiple``.

    ``evaluate(theta, key) -> (mean_return, env_steps)`` is one evaluation of
    ``n`` rollouts without exploration (a scalar of ``theta``'s dtype and an int32 count).
    """
    if mode not in MODES[1:]:
        raise ValueError(f"line search mode must be 'sequential' or 'batch', got {mode!r}")
    if max_multiple < 1:
        raise ValueError(f"line search max_multiple must be >= 1, got {max_multiple}")
    J = max_multiple
    key_of = lambda j: jax.random.fold_in(key, j)
    point = lambda j: theta + jnp.asarray(j, theta.dtype) * direction

    if mode == "batch":
        js = jnp.arange(J + 1)
        values, steps = jax.vmap(lambda j: evaluate(point(j), key_of(j)))(js)
        best = first_local_max(values)
        return LineSearchResult(point(best), best, values[best], values[0],
                                jnp.asarray(J + 1, jnp.int32), jnp.sum(steps))

    # R(0) is the loop's first evaluation (j = 0, at theta itself), so the evaluation is
    # traced and compiled once, not once before the loop and once in it
    def cond(c):
        return ~c[3]

    dtype = jnp.result_type(theta)

    def body(c):
        j, best, value, _, evals, steps, v0 = c
        first = j == 0
        v, s = evaluate(jnp.where(first, theta, point(j)), key_of(j))
        v, s = jnp.asarray(v, dtype), jnp.asarray(s, jnp.int32)   # the engine's own types
        improved = first | (v > value)
        return (j + 1, jnp.where(improved, j, best), jnp.where(improved, v, value),
                ~first & (~improved | (j >= J)), evals + 1, steps + s,
                jnp.where(first, v, v0))

    zero = jnp.zeros((), jnp.int32)
    nothing = jnp.zeros((), dtype)
    init = (zero, zero, nothing, jnp.zeros((), bool), zero, zero, nothing)
    _, best, value, _, evals, steps, v0 = jax.lax.while_loop(cond, body, init)
    return LineSearchResult(point(best), best, value, v0, evals, steps)


def transform(mode: str, evaluate: Callable, *, max_multiple: int, rollouts: int) -> Transform:
    """The line search as a transform, last: ``theta_{k+1}`` the first local maximum of
    ``R(j)`` along the EM step, its evaluations (``rollouts`` each, ``evaluate(theta, key,
    hp) -> (mean return, steps)``) counted in the rollouts and steps used. Off (``"off"``),
    or with rollouts told from outside (no key: ``ask_line``/``tell_line``), the identity."""
    if mode == "off":
        return Transform()

    def after(e: EStep) -> EStep:
        if e.ls_key is None:
            return e
        res = line_search(lambda th, k: evaluate(th, k, e.hp, e.scenarios), e.state.theta,
                          e.theta_em - e.state.theta, e.ls_key, max_multiple=max_multiple,
                          mode=mode)
        used = res.evaluations * rollouts
        return e._replace(theta=res.theta, rollouts=e.rollouts + used,
                          env_steps=e.env_steps + res.steps,
                          extra=dict(e.extra, ls_multiple=res.multiple, ls_rollouts=used,
                                     ls_gain=res.value - res.start_value))
    return Transform(after=after)
