"""Returns judged within their model, and the CVaR over models, for the EM methods
(``env.randomize.scenarios``, ``algo.cvar``; :mod:`mcem_jax.core.scenarios`; docs/design.md,
"Shared scenarios").

With ``K`` shared scenarios the iteration's ``m`` rollouts are ``K`` groups, group ``g`` the
rollouts that flew scenario ``g``. Before anything else sees them (reuse, selection, the
weighting), each rollout's statistics are made relative to its group's mean score ``c_g``
(the selection score of :mod:`~mcem_jax.methods.accel.elite`, per channel, over the group's
usable rollouts), so a rollout earns weight for beating the others on its own model, not for
drawing an easy one:

* rewards read as probabilities (no ``kl_bound``): the rollout's sums are divided by ``c_g``,
  its weight ``R_i / c_g`` (a ratio keeps a weight a probability; a group whose rewards are
  all 0 has no weight);
* the KL-bounded weighting: the group's mean is subtracted before the exponent,
  ``exp((R_i - c_g) / eta)`` (the episode form: the return, shifted; the step form: every
  reward of the rollout, by shifting its largest reward ``top``, about which its sums are
  kept), and the temperature is solved on the shifted scores.

Selection then ranks the relative scores, so a rollout is elite for how far it beats its own
group. With ``algo.cvar = eps`` only the groups of the worst ``ceil(eps K)`` scenarios (by
the group's mean score) take part; without scenarios, the worst ``ceil(eps m)`` rollouts
(EPOpt). The rollouts left out are no pool slot (``EStep.valid``), so reuse does not keep them.
"""

from __future__ import annotations

import jax.numpy as jnp

from mcem_jax.core import scenarios
from mcem_jax.methods.accel.base import EStep, Transform
from mcem_jax.methods.accel.elite import finite_rows, scores


def relative(stats, horizons, group, K: int, usable, form, rule: str, channel_of_param):
    """``stats`` judged within their groups (the module docstring)."""
    ch = jnp.asarray(channel_of_param)
    n = (horizons + 1).astype(stats.ret.dtype)[:, None]                       # (m, 1)
    per_step = rule != "return"
    s = stats.ret / n if per_step else stats.ret                            # (m, C)
    c = scenarios.group_means(s, group, K, usable)[0][group]                # (m, C)
    if form is None:                                   # probabilities: a ratio to the group
        f = jnp.where(c > 0, 1.0 / jnp.where(c > 0, c, 1.0), 0.0)           # (m, C)
        return stats._replace(num=stats.num * f[:, ch], num2=stats.num2 * f[:, ch],
                              den=stats.den * f, ret=stats.ret * f)
    out = stats._replace(ret=stats.ret - (c * n if per_step else c))
    wk = stats.weighting
    if wk is not None and wk.top is not None:          # the step form: every reward shifted
        c_step = c if per_step else scenarios.group_means(stats.ret / n, group, K,
                                                          usable)[0][group]
        out = out._replace(weighting=wk._replace(top=wk.top - c_step))
    return out


def kept(stats, horizons, group, K: int, usable, eps, rule: str):
    """The rollouts the CVaR at level ``eps`` keeps ``(m,)``:
    :func:`mcem_jax.core.scenarios.worst_groups` of their scores summed over channels."""
    s = jnp.sum(scores(stats.ret, horizons, usable, "per_step" if rule == "detrended"
                       else rule), -1)
    return scenarios.worst_groups(s, group, K, usable, eps)


def transform(form, rule: str, channel_of_param) -> Transform:
    """Shared scenarios and the CVaR as the chain's first transform: this iteration's rollouts
    rewritten (relative to their groups) and the CVaR's tail as ``EStep.valid``, before reuse
    adds its buffer. The identity without ``scenarios`` and ``cvar`` (read statically from
    ``hparams.env``)."""
    def before(e: EStep) -> EStep:
        K, on = scenarios.count(e.hp.env), scenarios.has_cvar(e.hp.env)
        if not K and not on:
            return e
        m = e.horizons.shape[0]
        group = scenarios.groups(m, max(K, 1))
        usable = finite_rows(e.stats)
        stats = e.stats
        extra = dict(e.extra)
        if on:
            eps = scenarios.cvar_level(e.hp.env, stats.ret.dtype)
            keep = kept(stats, e.horizons, group, K, usable, eps, rule)
            extra["cvar_rollouts"] = jnp.sum(keep)
        else:
            keep = jnp.ones((m,), bool)
        if K:
            stats = relative(stats, e.horizons, group, K, usable & keep, form, rule,
                             channel_of_param)
        return e._replace(stats=stats, pool=stats, valid=keep if on else e.valid, extra=extra)
    return Transform(before)
