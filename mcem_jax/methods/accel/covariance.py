"""A full exploration covariance adapted from the weighted rollouts (``algo.covariance =
"full"``; PI^BB / PI2-CMA, Stulp & Sigaud 2012, eq 6; docs/design.md, "KL-bounded weighting").

With one exploration ``eps_i`` per rollout (``exploration = "episode"``) drawn as ``eps_i =
sigma * (L z_i)``, ``z_i ~ N(0, I)``, the M-step's normalised rollout weights ``p_i`` (PoWER's
``w_i sum_t Q_it``, or the KL-bounded weighting's) give the next covariance about the old mean,

    C_{k+1} = sum_i p_i eps_i eps_i^T,     L_{k+1} L_{k+1}^T = C_{k+1} / (sigma sigma^T),

its diagonal clipped to ``[lo^2, hi^2]`` of ``sigma^2`` (``sigma_band``). A factor that is not
finite (too few rollouts with weight) keeps ``L_k``. ``"diag"`` is PoWER's adapted variance
(:mod:`~mcem_jax.methods.accel.variance`); ``"none"`` keeps the exploration as it is.
"""

from __future__ import annotations

import jax.numpy as jnp

from mcem_jax.methods.accel.base import EStep, Transform
from mcem_jax.methods.accel.variance import band_of

JITTER = 1e-6   # added to the diagonal of C / sigma^2 before the Cholesky factor


def next_factor(chol, sigma, w, den, eps_sum, steps, band):
    """``L_{k+1}`` from the pool's weights ``w`` ``(n,)``, ``den`` ``(n,)``, the rollouts'
    exploration sums ``(n, d)`` over ``steps`` ``(n,)``."""
    p = w * den
    total = jnp.sum(p)
    p = p / jnp.where(total > 0, total, 1.0)
    eps = eps_sum / jnp.maximum(steps, 1).astype(eps_sum.dtype)[:, None]
    z = eps / sigma
    c = jnp.einsum("n,ni,nj->ij", p, z, z)
    lo, hi = band
    var = jnp.diagonal(c)
    fix = jnp.sqrt(jnp.clip(var, lo * lo, hi * hi) / jnp.where(var > 0, var, 1.0))
    c = c * fix[:, None] * fix[None, :] + JITTER * jnp.eye(c.shape[0], dtype=c.dtype)
    new = jnp.linalg.cholesky(c)
    ok = (total > 0) & jnp.all(jnp.isfinite(new)) & jnp.all(var > 0)
    return jnp.where(ok, new, chol)


def transform(mode: str) -> Transform:
    """The full covariance as a transform after the M-step (other modes: the identity). One
    reward channel: the weights of a rollout are one number."""
    if mode != "full":
        return Transform()

    def after(e: EStep) -> EStep:
        w = jnp.where(e.usable, e.w[:, 0], 0.0)
        chol = next_factor(e.state.chol, e.sigma0, w, jnp.where(e.usable, e.pool.den[:, 0], 0.0),
                           e.pool.weighting.eps_sum, e.pool.steps, band_of(e.hp))
        return e._replace(chol=chol)
    return Transform(after=after)
