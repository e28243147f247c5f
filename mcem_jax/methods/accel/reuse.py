"""Rollout reuse ("importance sampling" in Kober's PoWER code, used on RobBa in thesis §3.3;
docs/design.md, "Reuse").

A fixed-size buffer keeps the best ``N`` rollouts of all past iterations as
sufficient statistics, with the parameters ``theta_old`` they ran under. A
stored rollout explored with ``theta_old + eps_t``; relative to the current
``theta_k`` its exploration is ``theta_old + eps_t - theta_k``, so with
``Delta = theta_old - theta_k`` (parameter ``j`` on its channel ``k(j)``):

    sum_t Q_t (Delta + eps_t)   = num  + Delta * den,
    sum_t Q_t (Delta + eps_t)^2 = num2 + 2 Delta * num + Delta^2 * den.

Each M-step runs on the pool "this iteration's ``m`` rollouts + the
buffer" (best-rollout selection, when on, picks from the pool), and the
buffer becomes the best ``N`` of the pool. Rollouts are ranked by their
score (:mod:`mcem_jax.methods.accel.elite`), summed over reward channels. With one
rollout per iteration and the elite equal to ``N`` this is Kober's PoWER
(the best ``N`` rollouts so far). As there, no likelihood ratio is applied:
the reuse is of the best rollouts, re-centred.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.statistics import RolloutStats, init_stats
from mcem_jax.methods.accel.base import EStep, Transform
from mcem_jax.methods.accel.elite import scores


class Buffer(NamedTuple):
    stats: RolloutStats    # (N, ...) as recorded, exploration relative to ``theta``
    theta: jax.Array       # (N, d)   the parameters each rollout ran under
    horizon: jax.Array     # (N,)     its drawn horizon T (T + 1 steps)
    valid: jax.Array       # (N,)     slot holds a rollout


def empty(N: int, d: int, K: int, dtype, weighting=None) -> Buffer:
    """``N`` empty slots (``weighting``: a zero :class:`~mcem_jax.core.statistics.Weighting`
    when the rollouts carry one)."""
    stats = jax.tree.map(lambda x: jnp.broadcast_to(x, (N,) + x.shape),
                         init_stats(d, K, dtype, weighting))
    return Buffer(stats, jnp.zeros((N, d), dtype), jnp.zeros((N,), jnp.int32),
                  jnp.zeros((N,), bool))


def recentre(stats: RolloutStats, theta_old, theta, channel_of_param) -> RolloutStats:
    """Statistics of rollouts run under ``theta_old`` (``(n, d)``) re-expressed relative to ``theta``."""
    ch = jnp.asarray(channel_of_param)
    delta = theta_old - theta                                  # (n, d)
    den = stats.den[:, ch]                                     # (n, d)
    return stats._replace(
        num=stats.num + delta * den,
        num2=stats.num2 + 2 * delta * stats.num + delta * delta * den,
        weighting=None if stats.weighting is None else _recentre_weighting(
            stats.weighting, stats.steps, delta, ch))


def _recentre_weighting(wk, steps, delta, ch):
    """The weighting's sums re-centred as ``num``/``num2`` are: per temperature, ``num_g +
    Delta den_g``; the exploration sums ``sum_t (Delta + eps_t) = eps_sum + n Delta``."""
    n = steps.astype(delta.dtype)[:, None]
    eps_sum = wk.eps_sum + n * delta
    eps2_sum = (None if wk.eps2_sum is None
                else wk.eps2_sum + 2 * delta * wk.eps_sum + n * delta * delta)
    if wk.top is None:
        return wk._replace(eps_sum=eps_sum, eps2_sum=eps2_sum)
    dg = delta[:, None, :]
    den = wk.den[:, :, ch]                                     # (n, G, d)
    return wk._replace(
        eps_sum=eps_sum, eps2_sum=eps2_sum, num=wk.num + dg * den,
        num2=None if wk.num2 is None else wk.num2 + 2 * dg * wk.num + dg * dg * den)


def pool(stats: RolloutStats, horizons, theta, buffer: Buffer, channel_of_param,
         valid=None):
    """This iteration's rollouts (run under ``theta``; ``valid``: those that take part, default
    all) followed by the buffer, re-centred.

    Returns ``(centred, pooled)``: the ``m + N`` rollouts' statistics relative to
    ``theta`` (for the M-step) and the same pool as recorded (a
    :class:`Buffer`, for :func:`refill`, so that stored statistics are never
    re-centred back and forth).
    """
    m = horizons.shape[0]
    cat = lambda a, b: jnp.concatenate([a, b], 0)
    centred = jax.tree.map(cat, stats, recentre(buffer.stats, buffer.theta, theta,
                                                channel_of_param))
    pooled = Buffer(jax.tree.map(cat, stats, buffer.stats),
                    cat(jnp.broadcast_to(theta, (m,) + theta.shape), buffer.theta),
                    cat(horizons, buffer.horizon),
                    cat(jnp.ones((m,), bool) if valid is None else valid, buffer.valid))
    return centred, pooled


def refill(pooled: Buffer, score, N: int) -> Buffer:
    """The best ``N`` rollouts of the pool by ``score`` (``(m+N,)``, ``-inf``: unusable)."""
    _, idx = jax.lax.top_k(score, N)
    best = jax.tree.map(lambda x: x[idx], pooled)
    return best._replace(valid=best.valid & jnp.isfinite(score[idx]))


def transform(N: int, channel_of_param, rule: str) -> Transform:
    """Reuse as a transform: the pool gains the re-centred buffer before the M-step, and the
    buffer becomes the pool's best ``N`` by the selection score (``rule``) after it."""
    if not N:
        return Transform()

    def before(e: EStep) -> EStep:
        centred, pooled = pool(e.stats, e.horizons, e.state.theta, e.state.buffer,
                               channel_of_param, e.valid)
        return e._replace(pool=centred, pool_h=pooled.horizon, valid=pooled.valid,
                          pooled=pooled)

    def after(e: EStep) -> EStep:
        score = jnp.sum(scores(e.pool.ret, e.pool_h, e.usable, rule), -1)
        buffer = refill(e.pooled, score, N)
        return e._replace(buffer=buffer, extra=dict(e.extra, buffer_fill=jnp.sum(buffer.valid)))
    return Transform(before, after)
