"""Exploration variance (Kober & Peters 2008; docs/design.md, "Variance adaptation"): constant, scheduled, or adapted as in PoWER.

The exploration standard deviation is ``sigma_k = sigma * s_k``, with
``sigma`` the traced hyperparameter and the per-parameter scale ``s_k``
carried in the algorithm state (``s_0 = 1``):

* ``"constant"``: ``s_k = 1``;
* ``"schedule"``: ``s_k = clip(decay^k, lo, hi)``;
* ``"adapt"``: ``sigma_{k+1}^2 = sum_i w_i sum_t Q_it eps_it^2 / sum_i w_i sum_t Q_it``
  over the rollouts of the M-step (the same weights ``w_i``: elite mask,
  ``1/(T_i+1)``, the reuse pool), then ``s_{k+1} = clip(sigma_{k+1} / sigma, lo, hi)``;
  a parameter whose channel earned no reward keeps its scale.

``decay``, ``lo`` and ``hi`` are traced (``EMHParams.sigma_decay`` and
``sigma_band``); the mode is static.
"""

from __future__ import annotations

import jax.numpy as jnp

from mcem_jax.methods.accel.base import EStep, Transform

MODES = ("constant", "schedule", "adapt")
DEFAULT_DECAY = 1.0
DEFAULT_BAND = (0.1, 10.0)


def next_scale(mode: str, scale, iteration, sigma, weights, num2, den, channel_of_param,
               decay, band):
    """``s_{k+1}`` from ``s_k``; ``iteration`` is ``k + 1``, ``weights`` ``(n, K)``.

    ``num2`` ``(n, d)`` and ``den`` ``(n, K)`` are the pool's statistics,
    finite and relative to the current parameters.
    """
    lo, hi = band
    if mode == "constant":
        return scale
    if mode == "schedule":
        s = jnp.asarray(decay, scale.dtype) ** iteration.astype(scale.dtype)
        return jnp.clip(jnp.broadcast_to(s, scale.shape), lo, hi)
    if mode == "adapt":
        ch = jnp.asarray(channel_of_param)
        top = jnp.sum(weights[:, ch] * num2, axis=0)              # (d,)
        bottom = jnp.sum(weights * den, axis=0)[ch]               # (d,)
        ok = (bottom > 0) & (top >= 0)
        var = top / jnp.where(ok, bottom, 1.0)
        return jnp.where(ok, jnp.clip(jnp.sqrt(var) / sigma, lo, hi), scale)
    raise ValueError(f"variance mode must be one of {MODES}, got {mode!r}")


def band_of(hp) -> tuple:
    """``(lo, hi)``: ``hparams.sigma_band``, or ``DEFAULT_BAND`` when it is unset."""
    band = DEFAULT_BAND if hp.sigma_band is None else hp.sigma_band
    return band[0], band[1]


def transform(mode: str, channel_of_param) -> Transform:
    """Variance as a transform: the next state's scale ``s_{k+1}`` from the M-step's weights
    and the pool's usable statistics (``"constant"``: the scale kept)."""
    def after(e: EStep) -> EStep:
        decay = DEFAULT_DECAY if e.hp.sigma_decay is None else e.hp.sigma_decay
        zero = lambda x: jnp.where(e.usable[:, None], x, 0.0)
        scale = next_scale(mode, e.state.sigma_scale, e.state.iteration + 1, e.sigma0, e.w,
                           zero(e.pool.num2), zero(e.pool.den), channel_of_param, decay,
                           band_of(e.hp))
        return e._replace(scale=scale)
    return Transform(after=after)
