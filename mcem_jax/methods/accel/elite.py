"""Acceleration 1: run the M-step on the best rollouts only (thesis §2.5.1).

Each rollout is scored per reward channel and only the best ``k`` per
channel enter the M-step (as in the cross-entropy method):

* PoWER (``rule="return"``):   ``R_i = sum_t r_it``;
* MCEM (``rule="per_step"``): ``R_i = (sum_{t=0}^{T_i} r_it) / (T_i + 1)``, the
  average reward per step of its drawn horizon, since lengths differ. The
  thesis divides by ``T_i``; dividing by the number of steps ``T_i + 1``
  is the same ranking for long rollouts and is defined for ``T_i = 0``;
* horizon-corrected (``rule="detrended"``, this project's): the per-step reward
  ``s_i`` with its linear trend in the rollout's length removed,
  ``R_i = s_i - beta (n_i - mean n)``, ``n_i = T_i + 1``, ``beta`` the least-squares
  slope of ``s`` on ``n`` over the rollouts being ranked. When the reward grows
  during an episode, a long rollout has a higher reward per step whatever its
  policy; detrended, it ranks high only if it beats what its length predicts.
  With one horizon for all (PoWER) it is the per-step ranking.

Rollouts with a non-finite value never count as elite.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mcem_jax.core.base import Option, in_range, positive_int
from mcem_jax.methods.accel.base import EStep, Transform

RULES = ("return", "per_step", "detrended")


def scores(ret, horizons, finite, rule: str):
    """Scores ``(m, K)`` from returns ``(m, K)`` and drawn horizons ``(m,)`` (``finite``:
    the rollouts that may be ranked)."""
    if rule == "return":
        s = ret
    elif rule in ("per_step", "detrended"):
        n = (horizons + 1).astype(ret.dtype)[:, None]
        s = ret / n
        if rule == "detrended":
            w = finite.astype(ret.dtype)[:, None]
            s0 = jnp.where(finite[:, None], s, 0.0)
            count = jnp.maximum(jnp.sum(w), 1.0)
            n_bar = jnp.sum(w * n) / count
            s_bar = jnp.sum(w * s0, 0) / count
            var = jnp.sum(w * (n - n_bar) ** 2)
            beta = jnp.where(var > 0, jnp.sum(w * (n - n_bar) * (s0 - s_bar), 0)
                             / jnp.where(var > 0, var, 1.0), 0.0)
            s = s - beta * (n - n_bar)
    else:
        raise ValueError(f"elite rule must be one of {RULES}, got {rule!r}")
    return jnp.where(finite[:, None], s, -jnp.inf)


def elite_mask(s, k: int):
    """``(m, K)`` 0/1 mask of the ``k`` best rollouts of each channel (all when ``k >= m``)."""
    m, K = s.shape
    if k <= 0 or k >= m:
        return jnp.ones_like(s)
    _, idx = jax.lax.top_k(s.T, k)                      # (K, k)
    mask = jnp.zeros((K, m), s.dtype).at[jnp.arange(K)[:, None], idx].set(1.0)
    return mask.T


def finite_rows(stats):
    """``(n,)``: the rollouts that flew finitely and whose statistics are all finite."""
    return (stats.finite & jnp.all(jnp.isfinite(stats.num), -1)
            & jnp.all(jnp.isfinite(stats.num2), -1) & jnp.all(jnp.isfinite(stats.den), -1))


def mstep_weights(stats, horizons, *, elite: int, elite_rule: str, valid=None):
    """Per-rollout, per-channel weights ``w_i = 1{i elite} / (T_i + 1)`` ``(n, K)`` and usability.

    A rollout is usable when ``valid`` (a filled slot) and :func:`finite_rows`.
    """
    finite = finite_rows(stats)
    usable = finite if valid is None else finite & valid
    s = scores(stats.ret, horizons, usable, elite_rule)
    mask = elite_mask(s, elite) * usable[:, None]
    w = mask / (horizons + 1).astype(stats.den.dtype)[:, None]
    return w, usable


def transform(k: int, rule: str) -> Transform:
    """Selection as a transform: the M-step's weights on the pool, the best ``k`` per channel
    by ``rule`` (``k = 0``: every usable rollout)."""
    def before(e: EStep) -> EStep:
        w, usable = mstep_weights(e.pool, e.pool_h, elite=k, elite_rule=rule, valid=e.valid)
        return e._replace(w=w, usable=usable)
    return Transform(before)


def selection_options():
    """The ``[algo]`` keys of best-rollout selection (``elite`` or ``elite_frac``)."""
    return {"elite": Option("int", 0, "best rollouts kept for the update (0: all)",
                            check=positive_int("algo.elite", 0)),
            "elite_frac": Option("float", 0.0, "the same as a fraction of algo.rollouts",
                                 check=in_range("algo.elite_frac", 0, 1))}


def resolve_elite(values: dict) -> int:
    """``algo.elite``, or ``ceil(elite_frac * rollouts)``; giving both is an error."""
    if values["elite"] and values["elite_frac"]:
        raise ValueError("give algo.elite (a count) or algo.elite_frac (a fraction), not both")
    return values["elite"] or math.ceil(values["elite_frac"] * values["rollouts"])
