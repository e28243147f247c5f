"""The temperature of a KL-bounded weighting (episodic REPS: Peters, Muelling & Altun 2010;
the survey of Deisenroth, Neumann & Peters 2013, §2.4.2.2; docs/design.md, "KL-bounded
weighting").

Samples ``i`` with prior weights ``q_i`` and scores ``s_i`` are reweighted to

    p_i = q_i exp(s_i / eta) / sum_j q_j exp(s_j / eta),

with the temperature ``eta`` that minimises REPS's dual

    g(eta) = eta * eps + eta * log sum_i q_i exp(s_i / eta)      (q normalised),

whose stationary point is ``KL(p || q) = eps``. Multiplying the scores by ``a > 0`` multiplies
``eta`` by ``a``; adding a constant cancels: ``p`` does not depend on the scores' scale or
offset. :func:`solve` finds ``eta`` by bisection in ``log eta`` (``KL`` falls as ``eta``
grows) with a fixed number of steps, so it compiles into the update with no host round trip.

:func:`grid` and :func:`mix` serve the per-step form (:mod:`mcem_jax.core.statistics`,
``StepWeights``), whose sums are streamed at a fixed set of temperatures because a rollout's
steps are reduced before the batch's temperature is known.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

BISECTION_STEPS = 32
# log(eta) is searched within +-SPAN of log(the scores' spread): below it the weights are all on
# the best sample (to float precision), above it they equal the prior
SPAN = 25.0
# the per-step form's temperatures: GRID_RATIO^(g - GRID // 2), g = 0 .. GRID - 1
GRID = 15
GRID_RATIO = 8.0


def _weights(s, logq, eta):
    """``log p`` for scores ``s`` ``(n,)`` at temperature ``eta`` (``logq``: ``-inf`` for an
    excluded sample)."""
    z = jnp.where(jnp.isfinite(logq), s / eta, -jnp.inf) + logq
    return z - jax.nn.logsumexp(z)


def bisect(too_peaked, lo, hi, steps: int):
    """The upper end of ``[lo, hi]`` after ``steps`` halvings towards the point where
    ``too_peaked(x)`` (true below it, false above: a KL falling as ``log eta`` grows) turns
    false: the side within the bound. A ``fori_loop``, so it compiles into the update."""
    def halve(_, ab):
        a, b = ab
        mid = 0.5 * (a + b)
        over = too_peaked(mid)
        return jnp.where(over, mid, a), jnp.where(over, b, mid)
    return jax.lax.fori_loop(0, steps, halve, (lo, hi))[1]


def solve(s, q, bound, steps: int = BISECTION_STEPS):
    """``(p, eta, kl)`` for one channel: scores ``s`` ``(n,)``, prior ``q`` ``(n,)`` (``>= 0``;
    0 excludes a sample, as does a non-finite score), the bound ``eps > 0``.

    When every included score is equal the weights are the prior (``eta = inf``); when even the
    greedy limit lies within the bound (``eps >= -log q_best``) the smallest temperature
    searched is taken (all weight on the best sample)."""
    s = jnp.asarray(s)
    keep = (q > 0) & jnp.isfinite(s)
    q = jnp.where(keep, q, 0.0)
    total = jnp.sum(q)
    logq = jnp.where(keep, jnp.log(jnp.where(keep, q, 1.0) / jnp.where(total > 0, total, 1.0)),
                     -jnp.inf)
    hi_s = jnp.max(jnp.where(keep, s, -jnp.inf))
    lo_s = jnp.min(jnp.where(keep, s, jnp.inf))
    spread = hi_s - lo_s
    flat = ~(spread > 0)                     # also: nothing kept
    s0 = jnp.where(keep, s - hi_s, 0.0)      # the offset cancels; this keeps exp() in range
    centre = jnp.log(jnp.where(flat, 1.0, spread))

    def kl_at(log_eta):
        logp = _weights(s0, logq, jnp.exp(log_eta))
        return jnp.sum(jnp.where(keep, jnp.exp(logp) * (logp - logq), 0.0))

    # too peaked above the bound: a larger temperature is needed
    b = bisect(lambda x: kl_at(x) > bound, centre - SPAN, centre + SPAN, steps)
    eta = jnp.where(flat, jnp.inf, jnp.exp(b))        # b: the side whose KL is within the bound
    logp = jnp.where(flat, logq, _weights(s0, logq, jnp.exp(b)))
    p = jnp.where(keep, jnp.exp(logp), 0.0)
    return p, eta, jnp.where(flat, 0.0, kl_at(b))


def solve_channels(s, q, bound, steps: int = BISECTION_STEPS):
    """:func:`solve` per reward channel: ``s`` and ``q`` ``(n, K)`` -> ``p`` ``(n, K)``,
    ``eta`` and ``kl`` ``(K,)``."""
    p, eta, got = jax.vmap(lambda a, b: solve(a, b, bound, steps), in_axes=(1, 1))(s, q)
    return p.T, eta, got


def grid(dtype=jnp.float32):
    """The per-step form's temperatures ``(GRID,)`` relative to its anchor, ``GRID_RATIO``
    apart around 1."""
    return jnp.asarray(GRID_RATIO, dtype) ** (jnp.arange(GRID, dtype=dtype) - GRID // 2)


def mix(kls, bound):
    """Of the grid's ``KL`` values ``(G,)`` (falling as the temperature grows), the mixture
    ``lam * p_{j-1} + (1 - lam) * p_j`` whose KL bound ``lam KL_{j-1} + (1 - lam) KL_j`` is
    ``eps`` (KL is convex, so the mixture's own KL is within it). Returns ``(weights (G,),
    within)``: ``within`` false when even the largest temperature exceeds the bound (its
    weights are taken)."""
    G = kls.shape[0]
    ok = kls <= bound
    j = jnp.argmax(ok)                       # the first (coolest) temperature within the bound
    within = jnp.any(ok)
    j = jnp.where(within, j, G - 1)
    prev = jnp.maximum(j - 1, 0)
    gap = kls[prev] - kls[j]
    lam = jnp.where((j > 0) & within & (gap > 0), (bound - kls[j]) / jnp.where(gap > 0, gap, 1.0),
                    0.0)
    lam = jnp.clip(lam, 0.0, 1.0)
    w = jnp.zeros((G,), kls.dtype).at[j].add(1.0 - lam).at[prev].add(lam)
    return w, within
