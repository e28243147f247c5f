"""Streaming per-rollout sufficient statistics of the E-step (thesis eqs 2.23-2.24;
docs/design.md, "Streaming E-step").

With ``Q_t = sum_{tau=t}^{T} b(tau) r_tau`` (weighted reward-to-go) the M-step
needs, per rollout, only

    sum_t Q_t eps_t = sum_tau b(tau) r_tau E_tau,   E_tau = sum_{t<=tau} eps_t,
    sum_t Q_t       = sum_tau b(tau) r_tau (tau + 1),

which a forward pass accumulates in O(parameters) memory, independent of the
horizon. With several reward channels, parameter ``j`` uses the channel
``k(j)`` that drives it: ``num_j = sum_tau b(tau) r_{tau,k(j)} E_{tau,j}``.
PoWER-style variance adaptation (:mod:`mcem_jax.methods.accel.variance`) also needs
``num2 = sum_t Q_t eps_t^2 = sum_tau b(tau) r_tau sum_{t<=tau} eps_t^2``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.base import Reducer, Step
from mcem_jax.core.temperature import GRID, grid


class RolloutStats(NamedTuple):
    """What one rollout contributes to the M-step, whatever its length."""

    num: jax.Array        # (d,)  sum_t Q_t eps_t, per parameter (its own channel)
    num2: jax.Array       # (d,)  sum_t Q_t eps_t^2 (zeros unless asked for)
    den: jax.Array        # (K,)  sum_t Q_t, per channel
    ret: jax.Array        # (K,)  undiscounted return sum_t r_t, per channel
    score: jax.Array      # ()    undiscounted sum of the environment's score (env.step_score)
    steps: jax.Array      # ()    steps taken (masked steps excluded)
    min_reward: jax.Array  # ()   smallest reward seen (+inf if none)
    finite: jax.Array     # ()    every reward and observation was finite
    weighting: "Weighting | None" = None   # the KL-bounded weighting's sums (None: off)


class Weighting(NamedTuple):
    """What the KL-bounded weighting (:mod:`mcem_jax.core.temperature`) needs of a rollout
    besides :class:`RolloutStats`; a field a form does not use is ``None``.

    The episode form (and the full covariance) reads the rollout's exploration sums. The step
    form streams, for each temperature ``eta_gk = a_k rho^(g - G // 2)`` of its grid (``a_k``
    the method state's anchor, ``temperature.grid``), the E-step's sums with ``b(t) r_t``
    replaced by ``b(t) exp((r_t - c) / eta_g)``, ``c`` the rollout's running largest reward
    (rescaled as it grows, so ``exp`` never overflows), and the first two moments of its
    rewards about ``c``, from which the batch's spread sets the anchor."""

    eps_sum: jax.Array = None    # (d,)    sum_t eps_t over the counted steps
    eps2_sum: jax.Array = None   # (d,)    sum_t eps_t^2 (variance adaptation)
    top: jax.Array = None        # (K,)    c: the largest counted reward (-inf: none yet)
    mass: jax.Array = None       # ()      sum_t b(t) (t + 1), the prior's mass
    mom1: jax.Array = None       # (K,)    sum_t b(t) (t + 1) (r_t - c)
    mom2: jax.Array = None       # (K,)    sum_t b(t) (t + 1) (r_t - c)^2
    den: jax.Array = None        # (G, K)  sum_t b(t) (t + 1) e_gt
    dev: jax.Array = None        # (G, K)  sum_t b(t) (t + 1) e_gt (r_t - c)
    num: jax.Array = None        # (G, d)  sum_t b(t) e_gt E_t        (parameter j: channel k(j))
    num2: jax.Array = None       # (G, d)  sum_t b(t) e_gt sum_{t'<=t} eps_t'^2 (or None)
    gridded: jax.Array = None    # ()      the sums are on an anchored grid (False: before one)


FORMS = ("episode", "step")


def init_weighting(form: str | None, d: int, K: int, dtype, *, second_moment: bool = False,
                   gridded=False):
    """The zero :class:`Weighting` of ``form`` (``None``: no weighting, ``None`` returned);
    ``gridded``: the step form's sums will be streamed on an anchored grid."""
    if form is None:
        return None
    z = lambda *shape: jnp.zeros(shape, dtype)
    sums = dict(eps_sum=z(d), eps2_sum=z(d) if second_moment else None)
    if form == "episode":
        return Weighting(**sums)
    if form == "step":
        return Weighting(**sums, top=jnp.full((K,), -jnp.inf, dtype), mass=z(), mom1=z(K),
                         mom2=z(K), den=z(GRID, K), dev=z(GRID, K), num=z(GRID, d),
                         num2=z(GRID, d) if second_moment else None,
                         gridded=jnp.asarray(gridded, bool))
    raise ValueError(f"weighting form must be one of {FORMS}, got {form!r}")


def init_stats(d: int, K: int, dtype=jnp.float32, weighting: Weighting | None = None
               ) -> RolloutStats:
    return RolloutStats(
        num=jnp.zeros((d,), dtype), num2=jnp.zeros((d,), dtype), den=jnp.zeros((K,), dtype),
        ret=jnp.zeros((K,), dtype), score=jnp.zeros((), dtype),
        steps=jnp.zeros((), jnp.int32), min_reward=jnp.full((), jnp.inf, dtype),
        finite=jnp.ones((), bool), weighting=weighting)


def weigh(acc: Weighting, t, reward, eps, cum_eps, cum_eps2, b_t, mask, channel_of_param,
          etas) -> Weighting:
    """:class:`Weighting` after step ``t`` (counted where ``mask``); ``etas`` ``(G, K)``: the step
    form's temperatures."""
    live = lambda new, old: jnp.where(mask, new, old)
    acc = acc._replace(
        eps_sum=live(acc.eps_sum + eps, acc.eps_sum),
        eps2_sum=None if acc.eps2_sum is None else live(acc.eps2_sum + eps * eps, acc.eps2_sum))
    if acc.top is None:                                  # the episode form
        return acc
    ch = jnp.asarray(channel_of_param)
    counted = mask & jnp.isfinite(reward)                # (K,)
    top = jnp.maximum(acc.top, jnp.where(counted, reward, -jnp.inf))
    shift = jnp.where(jnp.isfinite(acc.top), acc.top - top, 0.0)             # <= 0
    gap = jnp.where(counted, reward - top, 0.0)          # <= 0
    # one of the two is 0 (a new largest reward has no gap; any other moves no maximum), so
    # one exp serves both: the old sums' rescaling and the step's weight
    z = jnp.exp((shift + gap)[None] / etas)              # (G, K)
    up = (shift < 0)[None]
    fade = jnp.where(up, z, 1.0)
    e = jnp.where(counted[None], jnp.where(up, 1.0, z), 0.0)
    q = b_t * (t + 1).astype(b_t.dtype)
    qc = jnp.where(counted, q, 0.0)                      # (K,)
    # the moments about the new maximum: sum q (r - c') = sum q (r - c) + shift * sum q
    mom1 = acc.mom1 + shift * acc.mass
    mom2 = acc.mom2 + 2 * shift * acc.mom1 + shift * shift * acc.mass
    return Weighting(
        eps_sum=acc.eps_sum, eps2_sum=acc.eps2_sum, top=top,
        mass=acc.mass + jnp.where(mask, q, 0), mom1=mom1 + qc * gap, mom2=mom2 + qc * gap * gap,
        den=fade * acc.den + q * e,
        dev=fade * (acc.dev + shift[None] * acc.den) + q * e * gap[None],
        num=fade[:, ch] * acc.num + b_t * e[:, ch] * cum_eps,
        num2=None if acc.num2 is None else fade[:, ch] * acc.num2 + b_t * e[:, ch] * cum_eps2,
        gridded=acc.gridded)


class Returns(NamedTuple):
    """What one rollout earned, without the M-step's sums: an evaluation's or a black-box
    candidate's record (:func:`returns_reducer`); the same fields as :class:`RolloutStats`."""

    ret: jax.Array        # (K,)
    score: jax.Array      # ()
    steps: jax.Array      # ()
    min_reward: jax.Array  # ()
    finite: jax.Array     # ()


def _earned(acc, reward, mask, obs_finite, score):
    """The fields of :class:`Returns` after one more step (``score`` ``None``: the rewards'
    sum), for :func:`accumulate` and :func:`returns_reducer` alike."""
    finite = jnp.all(jnp.isfinite(reward)) & obs_finite
    r = jnp.where(mask, reward, 0.0)
    return r, dict(
        ret=acc.ret + r,
        score=acc.score + jnp.where(mask, jnp.sum(reward) if score is None else score, 0.0),
        steps=acc.steps + mask.astype(jnp.int32),
        min_reward=jnp.minimum(acc.min_reward, jnp.where(mask, jnp.min(reward), jnp.inf)),
        finite=acc.finite & jnp.where(mask, finite, True))


def accumulate(stats: RolloutStats, t, reward, cum_eps, b_t, mask, channel_of_param, obs_finite=True,
               cum_eps2=None, score=None, eps=None, etas=None):
    """Add step ``t`` (reward vector ``(K,)``, cumulative exploration ``E_t``) if ``mask``.

    ``cum_eps2`` (``sum_{t'<=t} eps_t'^2``), when given, feeds ``num2``; ``score``
    (default: the sum of the rewards) feeds ``score``; ``eps`` (the step's exploration) and
    ``etas`` feed ``stats.weighting`` when it is on (:func:`weigh`).
    """
    r, earned = _earned(stats, reward, mask, obs_finite, score)
    w = b_t * r
    channel = jnp.asarray(channel_of_param)
    weighting = stats.weighting
    if weighting is not None:
        weighting = weigh(weighting, t, reward, eps, cum_eps, cum_eps2, b_t, mask,
                          channel_of_param, etas)
    return RolloutStats(
        num=stats.num + w[channel] * cum_eps,
        num2=stats.num2 if cum_eps2 is None else stats.num2 + w[channel] * cum_eps2,
        den=stats.den + w * (t + 1).astype(w.dtype),
        **earned, weighting=weighting)


def em_reducer(b0, rho, channel_of_param, d: int, K: int, dtype, *,
               second_moment: bool = False, weighting: str | None = None,
               anchor=None) -> Reducer:
    """The E-step's :class:`~mcem_jax.core.base.Reducer`: a rollout's :class:`RolloutStats`, with
    ``E_t = sum_{t'<=t} eps_t'`` carried and ``b(t) = b0 rho^t`` (thesis eqs 2.23-2.24);
    ``second_moment`` also carries ``sum_{t'<=t} eps_t'^2`` for ``num2``; ``weighting``
    (``"episode"`` or ``"step"``) also the KL-bounded weighting's sums (:class:`Weighting`), the
    step form's on the grid around ``anchor`` ``(K,)`` (NaN: none yet; the sums are then
    marked as not gridded)."""
    if weighting == "step":
        anchor = jnp.full((K,), jnp.nan, dtype) if anchor is None else jnp.asarray(anchor, dtype)
        gridded = jnp.all(jnp.isfinite(anchor))
        etas = grid(dtype)[:, None] * jnp.where(jnp.isfinite(anchor), anchor, 1.0)[None]
    else:
        etas = gridded = None

    def init():
        zeros = jnp.zeros((d,), dtype)
        w = init_weighting(weighting, d, K, dtype, second_moment=second_moment, gridded=gridded)
        return zeros, zeros if second_moment else None, init_stats(d, K, dtype, w)

    def step(carry, s: Step):
        cum_eps, cum_eps2, stats = carry
        cum_eps = cum_eps + s.eps
        cum_eps2 = cum_eps2 + s.eps * s.eps if second_moment else None
        b_t = b0 * rho ** s.t.astype(dtype)
        return cum_eps, cum_eps2, accumulate(stats, s.t, s.reward, cum_eps, b_t, s.mask,
                                             channel_of_param, s.obs_finite, cum_eps2, s.score,
                                             s.eps, etas)
    return Reducer(init, step, lambda carry: carry[2])


def returns_reducer(K: int, dtype) -> Reducer:
    """A rollout's :class:`Returns`: the reducer of evaluations and black-box candidates."""
    def init():
        return Returns(ret=jnp.zeros((K,), dtype), score=jnp.zeros((), dtype),
                       steps=jnp.zeros((), jnp.int32), min_reward=jnp.full((), jnp.inf, dtype),
                       finite=jnp.ones((), bool))

    return Reducer(init, lambda acc, s: Returns(**_earned(acc, s.reward, s.mask, s.obs_finite,
                                                          s.score)[1]))


def taken_and_failed(results, m: int, T: int):
    """``results.mask`` ``(m, T)`` and ``results.failed`` ``(m,)`` as booleans, their defaults
    (every step taken, no rollout failed) where they are ``None``."""
    taken = jnp.ones((m, T), bool) if results.mask is None else jnp.asarray(results.mask, bool)
    failed = jnp.zeros((m,), bool) if results.failed is None else jnp.asarray(results.failed, bool)
    return taken, failed


def reduce_steps(reducer: Reducer, eps, horizons, results, dtype):
    """``reducer`` run over the recorded steps of rollouts flown elsewhere
    (``mcem_jax.core.base.Results``): the file flyer of the loop the compiled rollouts run.
    ``eps`` ``(m, T, d)`` (or ``(m, 1, d)``: one draw per rollout), ``horizons`` ``(m,)``. A
    step counts where ``results.mask`` (default: all) and ``t <= horizons[i]``; a rollout
    marked ``results.failed`` has its rewards zeroed and ``finite`` false (when its record
    has one). The steps show the reducer ``results.obs[i, t]`` as ``Step.obs`` when the
    results carry observations (else ``None``). Returns the per-rollout outputs, stacked."""
    rewards = jnp.asarray(results.rewards)
    m, T = rewards.shape[:2]
    rewards = rewards.reshape(m, T, -1)
    mask, failed = taken_and_failed(results, m, T)
    eps = jnp.broadcast_to(eps, (m, T, eps.shape[-1])) if eps.shape[1] == 1 else eps[:, :T]

    obs = None if getattr(results, "obs", None) is None else jnp.asarray(results.obs)[:, :T]

    def one(eps_i, r_i, mask_i, horizon, bad, obs_i):
        def step(carry, x):
            acc, t = carry
            e, r, mk, o = x
            live = mk & (t <= horizon) & ~bad
            acc = reducer.step(acc, Step(t, o, None, e, jnp.where(bad, 0.0, r.astype(dtype)),
                                         live, jnp.ones((), bool), None))
            return (acc, t + 1), None
        out = reducer.done(jax.lax.scan(step, (reducer.init(), jnp.zeros((), jnp.int32)),
                                        (eps_i, r_i, mask_i, obs_i))[0][0])
        return out._replace(finite=out.finite & ~bad) if hasattr(out, "finite") else out
    return jax.vmap(one)(eps, rewards, mask, horizons, failed, obs)


def stats_from_steps(eps, horizons, results, b0, rho, channel_of_param, K: int, *,
                     second_moment: bool = False, weighting: str | None = None,
                     anchor=None) -> RolloutStats:
    """Per-rollout :class:`RolloutStats` of rollouts flown elsewhere: :func:`em_reducer` over
    their recorded steps (:func:`reduce_steps`), the numbers the rollout loop streams."""
    rewards = jnp.asarray(results.rewards)
    got = rewards.reshape(rewards.shape[:2] + (-1,)).shape[-1]
    if got != K:
        raise ValueError(f"results.rewards must have {K} reward channel(s) per step, got "
                         f"shape {rewards.shape}")
    reducer = em_reducer(b0, rho, channel_of_param, eps.shape[-1], K, eps.dtype,
                         second_moment=second_moment, weighting=weighting, anchor=anchor)
    return reduce_steps(reducer, eps, horizons, results, eps.dtype)


class StepReturns(NamedTuple):
    """Rollouts flown elsewhere reduced to what the gradient and black-box methods read."""

    rewards: jax.Array    # (m, T) the reward channels summed, 0 where a step does not count
    live: jax.Array       # (m, T) the step was taken and is within the horizon
    ret: jax.Array        # (m,)   undiscounted return (0 for an unusable rollout)
    steps: jax.Array      # (m,)   steps taken
    good: jax.Array       # (m,)   not failed, every counted reward finite


def returns_from_steps(results, horizons) -> StepReturns:
    """``results`` (``mcem_jax.core.base.Results``, rewards ``(m, T)`` or ``(m, T, K)``) of rollouts
    with these ``horizons``: a step counts where ``results.mask`` (default: all) and
    ``t <= horizons[i]``; a rollout marked ``results.failed`` or with a NaN or inf among its
    counted rewards is unusable (``good`` false, its rewards zeroed)."""
    rewards = jnp.asarray(results.rewards)
    m, T = rewards.shape[:2]
    rewards = jnp.sum(rewards.reshape(m, T, -1), -1)
    taken, failed = taken_and_failed(results, m, T)
    live = taken & (jnp.arange(T)[None] <= jnp.asarray(horizons)[:, None])
    good = ~failed & jnp.all(jnp.where(live, jnp.isfinite(rewards), True), -1)
    counted = live & good[:, None]
    rewards = jnp.where(counted, rewards, 0.0)
    return StepReturns(rewards, live, jnp.sum(rewards, -1), jnp.sum(live, -1, dtype=jnp.int32),
                       good)


def returns_of(stats: RolloutStats) -> StepReturns:
    """The :class:`StepReturns` of rollouts flown here (no per-step rewards: ``None``)."""
    ret = jnp.sum(stats.ret, -1)
    good = stats.finite & jnp.isfinite(ret)
    return StepReturns(None, None, jnp.where(good, ret, 0.0), stats.steps, good)
