"""The KL-bounded weighting of the M-step (``algo.kl_bound``; docs/design.md, "KL-bounded
weighting"): the reward's scale found from the batch, as episodic REPS finds it (Peters,
Muelling & Altun 2010; :mod:`mcem_jax.core.temperature`).

The EM update reads rewards as probabilities: ``theta + sum p E / ...`` with weights ``b(t)
r_t``. With a bound ``eps`` the rewards are exponentiated instead, at the temperature that puts
the normalised weights ``eps`` from the prior in KL, so any finite reward (a cost included)
works, and multiplying or shifting the rewards changes nothing. Two forms:

* ``"episode"`` (PoWER's default; REPS): rollout ``i`` of the M-step's pool weighs
  ``p_i ~ 1{i selected} exp(s_i / eta)``, ``s_i`` its selection score (PoWER: its return;
  :mod:`~mcem_jax.methods.accel.elite`), and the step is ``sum_i p_i mean_t eps_it``;
* ``"step"`` (MCEM's default): the reward event ``(i, t)`` weighs ``p_it ~ w_i b(t) (t + 1)
  exp(r_it / eta)``, the MCEM E-step (thesis eqs 2.23-2.24) with ``r`` exponentiated, and the
  step is ``sum_it p_it E_it / (t + 1)``. A rollout is reduced before the batch's ``eta`` is
  known, so its sums are streamed at the temperatures of a grid (memory ``GRID x d`` per
  rollout, flat in the horizon) centred on the spread of the first batch's rewards, and the
  update is the mixture of the two neighbouring temperatures whose KL bound is ``eps``
  (``temperature.mix``). The first batch itself takes the episode form.

Either way the pool's ``num``/``den``/``num2`` are replaced by the weighted ones, scaled so that
the M-step's ``sum_i w_i num_i / sum_i w_i den_i`` is the weighted mean above: selection, reuse,
variance adaptation and the line search compose with it unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mcem_jax.core import temperature
from mcem_jax.core.statistics import FORMS  # noqa: F401  (the forms' names, which configs read)
from mcem_jax.methods.accel.base import EStep, Transform
from mcem_jax.methods.accel.elite import scores


def episode(pool, horizons, w, usable, rule: str, bound, channel_of_param):
    """``(num, den, num2, metrics)`` of the episode form: ``den_i = p_i (T_i + 1)``, ``num_i =
    den_i mean_t eps_it``, ``num2_i = den_i mean_t eps_it^2``."""
    ch = jnp.asarray(channel_of_param)
    s = scores(pool.ret, horizons, usable, rule)                       # (n, K)
    p, eta, got = temperature.solve_channels(s, (w > 0).astype(s.dtype), bound)
    n = jnp.maximum(pool.steps, 1).astype(s.dtype)[:, None]
    den = p * (horizons + 1).astype(s.dtype)[:, None]                  # sum_i w_i den_i = 1
    wk = pool.weighting
    num = den[:, ch] * wk.eps_sum / n
    num2 = pool.num2 if wk.eps2_sum is None else den[:, ch] * wk.eps2_sum / n
    return num, den, num2, dict(kl_temperature=eta, kl=got)


def _below_best(wk, w):
    """Each rollout's largest reward less the batch's, ``(n, K)`` (``-inf`` for a rollout
    without weight): the factor ``exp(. / eta)`` takes its sums to the batch's maximum."""
    top = jnp.where(w > 0, wk.top, -jnp.inf)
    best = jnp.max(top, 0)
    return jnp.where(jnp.isfinite(top) & jnp.isfinite(best), top - best, -jnp.inf)


def spread(pool, w):
    """The batch's spread of per-step rewards ``(K,)``: the ``q``-weighted standard deviation,
    ``q_it = w_i b(t) (t + 1)``, from each rollout's moments about its own maximum (NaN when
    every reward is equal). Scaling the rewards scales it; shifting them does not move it."""
    wk = pool.weighting
    rel = _below_best(wk, w)
    o = jnp.where(jnp.isfinite(rel), rel, 0.0)                        # (n, K) offsets <= 0
    mass = w * wk.mass[:, None]
    total = jnp.sum(mass, 0)
    m1 = jnp.sum(w * (wk.mom1 + o * wk.mass[:, None]), 0)
    m2 = jnp.sum(w * (wk.mom2 + 2 * o * wk.mom1 + o * o * wk.mass[:, None]), 0)
    safe = jnp.where(total > 0, total, 1.0)
    var = m2 / safe - (m1 / safe) ** 2
    return jnp.where((total > 0) & (var > 0), jnp.sqrt(jnp.maximum(var, 0.0)), jnp.nan)


def step(pool, w, channel_of_param, bound, anchor):
    """``(num, den, num2, metrics)`` of the step form: the grid's sums rescaled to the batch's
    largest reward, their KL per temperature, and the mixture within the bound. ``anchor``
    ``(K,)``: the grid's centre the sums were streamed at; rows whose sums are not on it
    (``gridded`` false: streamed before the anchor was set) leave the sums out."""
    ch = jnp.asarray(channel_of_param)
    wk = pool.weighting
    etas = temperature.grid(wk.den.dtype)[:, None] * anchor[None]     # (G, K)
    w = jnp.where(wk.gridded[:, None], w, 0.0)
    rel = _below_best(wk, w)                                          # (n, K)
    f = jnp.exp(rel[:, None, :] / etas[None])                         # (n, G, K), 0: unused
    rel0 = jnp.where(jnp.isfinite(rel), rel, 0.0)[:, None, :]
    den_g = f * wk.den
    dev_g = f * (wk.dev + rel0 * wk.den)
    num_g = f[:, :, ch] * wk.num                                      # (n, G, d)
    total = jnp.einsum("nk,ngk->gk", w, den_g)                        # (G, K)
    prior = jnp.einsum("nk,n->k", w, wk.mass)                         # (K,)
    ok = (total > 0) & (prior > 0)
    safe = jnp.where(ok, total, 1.0)
    kls = jnp.where(ok, jnp.einsum("nk,ngk->gk", w, dev_g) / (etas * safe)
                    - jnp.log(safe / jnp.where(prior > 0, prior, 1.0)[None]), jnp.inf)
    mixed, within = jax.vmap(lambda k: temperature.mix(k, bound), in_axes=1, out_axes=(1, 0))(
        kls)                                                          # (G, K), (K,)
    coef = jnp.where(ok, mixed / safe, 0.0)                           # (G, K)
    den = jnp.einsum("gk,ngk->nk", coef, den_g)
    num = jnp.einsum("gd,ngd->nd", coef[:, ch], num_g)
    num2 = pool.num2 if wk.num2 is None else jnp.einsum("gd,ngd->nd", coef[:, ch],
                                                        f[:, :, ch] * wk.num2)
    log_eta = jnp.sum(mixed * jnp.log(etas), 0)
    got = jnp.sum(mixed * jnp.where(jnp.isfinite(kls), kls, 0.0), 0)
    return num, den, num2, dict(kl_temperature=jnp.exp(log_eta), kl=got,
                                kl_within=jnp.all(within))


def transform(form: str | None, channel_of_param, rule: str) -> Transform:
    """The weighting as a transform, after selection has set the M-step's weights ``w`` (``form``
    ``None``: the rewards as given). The bound is ``hparams.kl_bound`` (traced).

    The step form's grid is centred on the state's ``anchor``: the spread of the per-step
    rewards of the first batch it saw (``spread``), so it moves with the rewards' scale and
    the temperatures never leave it for long (they span ``GRID_RATIO^(+-GRID // 2)`` of it).
    That first batch, and any channel without an anchor yet, takes the episode form; the
    anchor then stays, so the reuse buffer's sums share one grid (the first batch's rollouts,
    streamed before it, are not kept for reuse)."""
    if form is None:
        return Transform()
    if form not in FORMS:
        raise ValueError(f"algo.kl_form must be one of {FORMS}, got {form!r}")

    def before(e: EStep) -> EStep:
        w = jnp.where(e.usable[:, None], e.w, 0.0)
        bound = jnp.asarray(e.hp.kl_bound, e.pool.den.dtype)
        ep = episode(e.pool, e.pool_h, w, e.usable, rule, bound, channel_of_param)
        anchor = e.anchor
        if form == "step":
            st = step(e.pool, w, channel_of_param, bound,
                      jnp.where(jnp.isfinite(e.state.anchor), e.state.anchor, 1.0))
            on = jnp.isfinite(e.state.anchor)                          # (K,)
            ch = jnp.asarray(channel_of_param)
            num = jnp.where(on[ch][None], st[0], ep[0])
            den = jnp.where(on[None], st[1], ep[1])
            num2 = jnp.where(on[ch][None], st[2], ep[2])
            extra = {k: jnp.where(on, st[3][k], ep[3][k]) for k in ("kl_temperature", "kl")}
            extra["kl_within"] = st[3]["kl_within"] | ~jnp.all(on)
            anchor = jnp.where(on, e.state.anchor, spread(e.pool, w))
            if e.pooled is not None:
                # rollouts streamed before the anchor cannot join later grids: not kept for reuse
                gridded = e.pooled.stats.weighting.gridded
                e = e._replace(pooled=e.pooled._replace(valid=e.pooled.valid & gridded))
        else:
            num, den, num2, extra = ep
        zero = lambda x: jnp.where(e.usable.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)
        # the rewards are no longer probabilities: no negative-reward flag from the M-step
        pool = e.pool._replace(num=zero(num), den=zero(den), num2=zero(num2),
                               min_reward=jnp.full_like(e.pool.min_reward, jnp.inf))
        extra = {k: jnp.mean(v) if k != "kl_within" else v for k, v in extra.items()}
        return e._replace(pool=pool, anchor=anchor, extra=dict(e.extra or {}, **extra))
    return Transform(before)
