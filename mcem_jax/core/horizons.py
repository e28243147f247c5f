"""The two geometric distributions of MCEM (thesis §2.2, eqs 2.10-2.11; Vlassis et al. 2009) and PoWER's fixed horizon.

* horizon prior ``a(T) = (1 - delta) delta^T``, ``T = 0, 1, ...``, truncated to
  ``T < T_max`` (a rollout of horizon ``T`` takes ``T + 1`` steps,
  ``t = 0..T``, so it fits a scan of ``T_max`` steps);
* reward weights ``b(t) = (1 - gamma/delta) (gamma/delta)^t``;
* each rollout enters the M-step with weight ``1 / (T_i + 1)``.

Truncation: ``"renormalise"`` (default) draws from ``a(T)`` conditioned on
``T < T_max``, ``P(T) = (1 - delta) delta^T / (1 - delta^T_max)``;
``"clip"`` draws from the untruncated prior and clips to ``T_max - 1``
(piling the tail's mass, ``delta^(T_max-1)``, on the last horizon).

PoWER is the special case ``a(T) = 1{T = H - 1}`` (``H`` steps) and constant
``b(t) = 1/H``: then the weights cancel in the M-step's ratio.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

TRUNCATIONS = ("renormalise", "clip")


def sample_horizons(key, m: int, delta, T_max: int, truncation: str = "renormalise"):
    """``m`` horizons ``T_i ~ a(T)`` truncated to ``0 <= T_i < T_max`` (inverse CDF, one uniform each)."""
    if truncation not in TRUNCATIONS:
        raise ValueError(f"truncation must be one of {TRUNCATIONS}, got {truncation!r}")
    u = jax.random.uniform(key, (m,))
    delta = jnp.asarray(delta, u.dtype)
    log_delta = jnp.log(jnp.minimum(delta, 1.0))
    safe_log = jnp.where(log_delta < 0, log_delta, -1.0)
    if truncation == "renormalise":
        # P(T >= k) = (delta^k - delta^N) / (1 - delta^N)  <=>  T = floor(log(1 - u (1 - delta^N)) / log delta)
        tail = -jnp.expm1(T_max * safe_log)          # 1 - delta^N, accurate near delta = 1
        geometric = jnp.floor(jnp.log1p(-u * tail) / safe_log)
        uniform = jnp.floor(u * T_max)               # the delta -> 1 limit
    else:
        geometric = jnp.floor(jnp.log1p(-u) / safe_log)
        uniform = jnp.full_like(u, T_max - 1)        # delta = 1: infinite mean, all clipped
    T = jnp.where(log_delta < 0, geometric, uniform)
    return jnp.clip(T, 0, T_max - 1).astype(jnp.int32)


def horizon_probabilities(delta: float, T_max: int, truncation: str = "renormalise"):
    """The exact distribution sampled by :func:`sample_horizons` (for tests and docs)."""
    T = jnp.arange(T_max)
    if delta >= 1.0:
        if truncation == "renormalise":
            return jnp.full((T_max,), 1.0 / T_max)
        return jnp.zeros((T_max,)).at[-1].set(1.0)
    p = (1 - delta) * delta ** T
    if truncation == "renormalise":
        return p / (1 - delta ** T_max)
    return p.at[-1].set(delta ** (T_max - 1))


def geometric_weights(gamma, delta):
    """``(b0, rho)`` with ``b(t) = b0 * rho^t``: ``b0 = 1 - gamma/delta``, ``rho = gamma/delta``."""
    rho = jnp.asarray(gamma) / jnp.asarray(delta)
    return 1.0 - rho, rho


def uniform_weights(H: int):
    """``(b0, rho)`` for PoWER's constant ``b(t) = 1/H``."""
    return jnp.asarray(1.0 / H), jnp.asarray(1.0)
