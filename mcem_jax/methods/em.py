"""MCEM (Vlassis et al. 2009) and PoWER (Kober & Peters 2008): one implementation.

One iteration from ``theta_k`` (Vlassis et al. 2009, §3; thesis §2.3):

1. draw ``T_i ~ a(T)`` and run ``m`` rollouts with exploration ``eps_it``;
2. ``Q_it = sum_{tau=t}^{T_i} b(tau) r_{i,tau}``;
3. ``theta_{k+1} = theta_k + [sum_i 1/(T_i+1) sum_t Q_it eps_it] / [sum_i 1/(T_i+1) sum_t Q_it]``.

PoWER is the case ``a(T) = 1{T = H-1}`` (``H`` steps) and constant ``b``
(Kober & Peters 2008, eq 7; thesis §2.4); both are computed from streaming statistics
(:mod:`mcem_jax.core.statistics`), optionally on the best rollouts only
(:mod:`mcem_jax.methods.accel.elite`). With ``K`` reward channels each parameter is
updated by the channel that drives it (``policy.channel_of_param``).

Static (shape-changing) configuration is :class:`EMConfig`; everything else
is traced data in :class:`EMHParams`, so a sweep over ``gamma``, ``delta``,
``sigma`` or an environment parameter is a ``vmap`` of the same compiled update.

Bad data never reaches ``theta``: rollouts with a non-finite reward or
observation are dropped from the M-step (``metrics['nonfinite_rollouts']``);
a negative reward among the counted steps (the EM update needs
non-negative rewards) leaves ``theta`` unchanged and sets
``metrics.negative_reward``; a channel whose counted rewards are all zero (a 0/0 update)
leaves it unchanged too and sets ``metrics.no_reward``. :func:`mcem_jax.training.loop.train` turns
the first two into errors.

The accelerations all happen inside the same update: best-rollout selection
(:mod:`~mcem_jax.methods.accel.elite`), rollout reuse (:mod:`~mcem_jax.methods.accel.reuse`:
the M-step runs on this iteration's rollouts plus the best ``N`` of the
past), exploration variance (:mod:`~mcem_jax.methods.accel.variance`) and, last,
the line search along the EM step (:mod:`~mcem_jax.methods.accel.line_search`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.base import (Algorithm, BuildContext, LinePlan, Method, Metrics, Option, Plan,
                                Results, check_range, concrete, in_range, param_vector,
                                positive_int, register_method, validated)
from mcem_jax.core.environment import Env
from mcem_jax.core.horizons import TRUNCATIONS, geometric_weights, sample_horizons, uniform_weights
from mcem_jax.core.policies import Policy
from mcem_jax.core import scenarios
from mcem_jax.core.randomize import models
from mcem_jax.core.rollout import (ROLLOUT_AXES, auto_axis, auto_block, auto_chunk, evaluate,
                                   exploration, rollouts)
from mcem_jax.core.statistics import RolloutStats, em_reducer, init_weighting, stats_from_steps
from mcem_jax.methods.accel import elite
from mcem_jax.methods.accel import line_search as ls
from mcem_jax.methods.accel import covariance, reuse, variance, weighting
from mcem_jax.methods.accel import scenarios as by_scenario
from mcem_jax.methods.accel.base import EStep, chain
from mcem_jax.methods.accel.elite import RULES, mstep_weights, resolve_elite, selection_options

ALGORITHMS = ("mcem", "power")
EXPLORATIONS = ("step", "episode")


class EMConfig(NamedTuple):
    """Static configuration: changing any field recompiles."""

    algo: str = "mcem"              # "mcem" | "power"
    rollouts: int = 50              # m
    T_max: int = 100                # MCEM: longest rollout (steps); PoWER: H (steps)
    elite: int = 0                  # best-k rollouts per channel in the M-step (0: all)
    exploration: str = "step"       # "step": eps drawn every step; "episode": once per rollout
    truncation: str = "renormalise"  # how a(T) is cut at T_max (see horizons.py)
    horizon: str | None = None      # override: "geometric" (MCEM) | "fixed" (PoWER)
    weights: str | None = None      # override: "geometric" (MCEM) | "uniform" (PoWER)
    elite_rule: str | None = None   # override: "per_step" (MCEM) | "return" (PoWER)
    line_search: str = "off"        # "off" | "sequential" (thesis) | "batch" (all multiples at once)
    ls_rollouts: int = 10           # n: rollouts per line-search evaluation (no exploration)
    ls_max: int = 10                # J: largest multiple of the EM step tried
    ls_steps: int = 0               # H: steps per evaluation rollout (0: T_max)
    reuse: int = 0                  # N: best past rollouts kept and reused (0: none)
    variance: str = "constant"      # "constant" | "schedule" | "adapt" (see accel/variance.py)
    rng_block: int | None = None    # exploring rollouts draw random numbers B steps at a time
                                    # (None: the engine's, rollout.auto_block; 0: per step)
    rollout_axis: str = "auto"      # where the rollouts sit in a step's arrays: "first" | "last"
                                    # | "auto" (the env's, rollout.auto_axis; speed only)
    narrow: bool = False            # the last live rollouts go on in a narrower batch (speed
                                    # only; rollout._run)
    chunk: int | None = None        # rollouts flown in batches of at most this many, one after
                                    # another (None: the engine's, rollout.auto_chunk; 0: one
                                    # batch; speed only)
    weighting: str | None = None    # the KL-bounded weighting's form, "episode" | "step" (None:
                                    # off, the rewards as given; accel/weighting.py)
    covariance: str = "none"        # "none" | "diag" (PoWER's adapted variance) | "full"

    def resolved(self, d: int = 1) -> "EMConfig":
        """The settings left to the engine filled in (``d``: the policy's parameters, which
        bound the default ``rng_block``)."""
        mcem = self.algo == "mcem"
        return self._replace(
            horizon=self.horizon or ("geometric" if mcem else "fixed"),
            weights=self.weights or ("geometric" if mcem else "uniform"),
            elite_rule=self.elite_rule or ("per_step" if mcem else "return"),
            ls_steps=self.ls_steps or self.T_max,
            rng_block=(auto_block(self.T_max, self.rollouts, d) if self.rng_block is None
                       else self.rng_block))


def check_exploration_hparams(hp) -> None:
    """``sigma > 0``, ``sigma_decay > 0``, ``sigma_band = (lo, hi)`` with ``0 < lo <= 1 <= hi``:
    the checks every EM hyperparameter type runs on concrete values."""
    check_range("algo.sigma", hp.sigma, 0, lo_open=True)
    if hp.sigma_decay is not None:
        check_range("algo.sigma_decay", hp.sigma_decay, 0, lo_open=True)
    band = concrete(hp.sigma_band) if hp.sigma_band is not None else None
    # (2,), or (..., 2) for hyperparameters stacked to be vmapped
    if band is not None and (band.shape[-1:] != (2,) or not np.all(np.isfinite(band))
                             or not np.all((0 < band[..., 0]) & (band[..., 0] <= 1)
                                           & (1 <= band[..., 1]))):
        raise ValueError("algo.sigma_band must be [lo, hi] with 0 < lo <= 1 <= hi (factors on "
                         f"algo.sigma), got {np.asarray(hp.sigma_band).tolist()!r}")


def check_kl_bound(hp) -> None:
    """``kl_bound`` unset (the weighting off) or a finite number ``> 0``."""
    if getattr(hp, "kl_bound", None) is not None:
        check_range("algo.kl_bound", hp.kl_bound, 0, lo_open=True)


def check_em_hparams(hp) -> None:
    """``0 < gamma < delta <= 1`` (``b(t) = (1 - gamma/delta)(gamma/delta)^t`` needs
    ``gamma/delta < 1``), and the exploration checks."""
    check_range("algo.gamma", hp.gamma, 0, 1, lo_open=True, hi_open=True)
    check_range("algo.delta", hp.delta, 0, 1, lo_open=True)
    g, d = concrete(hp.gamma), concrete(hp.delta)
    if g is not None and d is not None and np.any(g >= d):
        raise ValueError(f"algo.gamma = {hp.gamma} must be < algo.delta = {hp.delta} "
                         "(b(t) = (1 - gamma/delta)(gamma/delta)^t needs gamma/delta < 1)")
    check_exploration_hparams(hp)
    check_kl_bound(hp)


def check_power_hparams(hp) -> None:
    check_exploration_hparams(hp)
    check_kl_bound(hp)


@validated(check_em_hparams)
class EMHParams(NamedTuple):
    """Traced hyperparameters of MCEM (a pytree): sweep them with ``vmap``. Built from concrete
    values they are checked (``ValueError`` naming the field); traced values are not."""

    gamma: Any       # reward-weight discount, 0 < gamma < delta
    delta: Any       # horizon-prior parameter, delta <= 1
    sigma: Any       # (d,) exploration standard deviations (at the start, if adapted)
    env: Any         # the environment's params pytree
    sigma_decay: Any = None  # "schedule": s_k = decay^k (None: 1.0)
    sigma_band: Any = None   # (lo, hi) clip of the scale s_k (None: (0.1, 10.0))
    kl_bound: Any = None     # eps of the KL-bounded weighting (None: off; accel/weighting.py)


@validated(check_power_hparams)
class PoWERHParams(NamedTuple):
    """Traced hyperparameters of PoWER (and REPS): its horizon is fixed and its weights
    constant, so it has no ``gamma``/``delta``."""

    sigma: Any
    env: Any
    sigma_decay: Any = None
    sigma_band: Any = None
    kl_bound: Any = None


class EMState(NamedTuple):
    theta: jax.Array
    iteration: jax.Array
    sigma_scale: jax.Array   # (d,) exploration std is hparams.sigma * sigma_scale
    buffer: reuse.Buffer     # best past rollouts (size EMConfig.reuse; may be 0)
    chol: jax.Array = None   # (d, d) covariance = "full": eps = sigma * (L z) (None: diagonal)
    anchor: jax.Array = None  # (K,) the step form's grid centre (NaN until its first batch)


class PoWERConfig(NamedTuple):
    """PoWER's static configuration: ``H`` steps per rollout (MCEM's ``EMConfig`` with a fixed
    horizon ``H - 1`` and constant weights ``1/H``); the accelerations as in ``EMConfig``."""

    rollouts: int = 50
    H: int = 100
    elite: int = 0
    exploration: str = "step"
    line_search: str = "off"
    ls_rollouts: int = 10
    ls_max: int = 10
    ls_steps: int = 0
    reuse: int = 0
    variance: str = "constant"
    rng_block: int | None = None
    rollout_axis: str = "auto"
    narrow: bool = False
    chunk: int | None = None
    elite_rule: str | None = None   # override: "return" (PoWER) | "per_step" | "detrended"
    weighting: str | None = None    # "episode" | "step" | None (EMConfig's)
    covariance: str = "none"

    def em_config(self) -> EMConfig:
        fields = self._asdict()
        return EMConfig(algo="power", T_max=fields.pop("H"), **fields)


class REPSConfig(NamedTuple):
    """Episodic REPS's static configuration (Peters, Muelling & Altun 2010): PoWER's with one
    exploration per rollout and the episode form of the KL-bounded weighting, always on."""

    rollouts: int = 50
    H: int = 100
    elite: int = 0
    line_search: str = "off"
    ls_rollouts: int = 10
    ls_max: int = 10
    ls_steps: int = 0
    reuse: int = 0
    rng_block: int | None = None
    rollout_axis: str = "auto"
    chunk: int | None = None
    covariance: str = "diag"

    def em_config(self) -> EMConfig:
        fields = self._asdict()
        return EMConfig(algo="power", T_max=fields.pop("H"), exploration="episode",
                        weighting="episode", **fields)


COVARIANCES = ("none", "diag", "full")


def as_em_config(config) -> EMConfig:
    """``config`` as an :class:`EMConfig` (PoWER's and REPS's have ``em_config()``)."""
    return config.em_config() if hasattr(config, "em_config") else config


def check_config(cfg) -> None:
    """Static checks, with the config's field names (``ValueError``)."""
    if hasattr(cfg, "em_config") and cfg.H < 1:
        raise ValueError(f"algo.H must be >= 1, got {cfg.H}")
    cfg = as_em_config(cfg)

    def bad(msg):
        raise ValueError(msg)
    if cfg.algo not in ALGORITHMS:
        bad(f"algo.name must be one of {ALGORITHMS}, got {cfg.algo!r}")
    if cfg.rollouts < 1:
        bad(f"algo.rollouts must be >= 1, got {cfg.rollouts}")
    if cfg.T_max < 1:
        bad(f"algo.T_max must be >= 1, got {cfg.T_max}")
    if not 0 <= cfg.elite <= cfg.rollouts + max(cfg.reuse, 0):
        bad(f"algo.elite = {cfg.elite} must be between 0 and algo.rollouts = {cfg.rollouts}"
            + (f" + algo.reuse = {cfg.reuse}" if cfg.reuse else ""))
    if cfg.line_search not in ls.MODES:
        bad(f"algo.line_search must be one of {ls.MODES}, got {cfg.line_search!r}")
    for name in ("ls_rollouts", "ls_max"):
        if getattr(cfg, name) < 1:
            bad(f"algo.{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.ls_steps < 0:
        bad(f"algo.ls_steps must be >= 0 (0: T_max), got {cfg.ls_steps}")
    if cfg.reuse < 0:
        bad(f"algo.reuse must be >= 0, got {cfg.reuse}")
    if cfg.rng_block is not None and cfg.rng_block < 0:
        bad(f"algo.rng_block must be >= 0 (0: random numbers per step), got {cfg.rng_block}")
    if cfg.chunk is not None and cfg.chunk < 0:
        bad(f"algo.chunk must be >= 0 (0: all rollouts in one batch), got {cfg.chunk}")
    if cfg.rollout_axis != "auto" and cfg.rollout_axis not in ROLLOUT_AXES:
        bad(f"algo.rollout_axis must be one of {('auto',) + tuple(ROLLOUT_AXES)}, got "
            f"{cfg.rollout_axis!r}")
    if cfg.variance not in variance.MODES:
        bad(f"algo.variance must be one of {variance.MODES}, got {cfg.variance!r}")
    if cfg.exploration not in EXPLORATIONS:
        bad(f"algo.exploration must be one of {EXPLORATIONS}, got {cfg.exploration!r}")
    if cfg.truncation not in TRUNCATIONS:
        bad(f"algo.truncation must be one of {TRUNCATIONS}, got {cfg.truncation!r}")
    r = cfg.resolved()
    if r.horizon not in ("geometric", "fixed"):
        bad(f"algo.horizon must be 'geometric' or 'fixed', got {r.horizon!r}")
    if r.weights not in ("geometric", "uniform"):
        bad(f"algo.weights must be 'geometric' or 'uniform', got {r.weights!r}")
    if r.elite_rule not in RULES:
        bad(f"algo.score must be one of {RULES}, got {r.elite_rule!r}")
    if cfg.weighting is not None and cfg.weighting not in weighting.FORMS:
        bad(f"algo.kl_form must be one of {('auto',) + weighting.FORMS}, got {cfg.weighting!r}")
    if cfg.covariance not in COVARIANCES:
        bad(f"algo.covariance must be one of {COVARIANCES}, got {cfg.covariance!r}")
    if cfg.covariance != "none" and cfg.variance != "constant":
        bad(f"algo.covariance = {cfg.covariance!r} adapts the exploration itself; leave "
            f"algo.variance at 'constant' (got {cfg.variance!r})")
    if cfg.covariance == "full" and cfg.exploration != "episode":
        bad("algo.covariance = 'full' needs algo.exploration = 'episode' (one draw per rollout)")


def m_step(theta, stats: RolloutStats, horizons, *, elite: int, elite_rule: str,
           channel_of_param, valid=None, weights=None):
    """The M-step on per-rollout statistics: ``theta + sum_i w_i num_i / sum_i w_i den_i``.

    ``w_i = 1/(T_i + 1)`` times the elite mask; rows with ``valid`` false
    (empty reuse slots) are ignored. ``weights``: ``mstep_weights``' result, if the
    caller has it already. Returns ``(theta_new, info)``.
    """
    ch = jnp.asarray(channel_of_param)
    w, usable = weights or mstep_weights(stats, horizons, elite=elite, elite_rule=elite_rule,
                                         valid=valid)
    num = jnp.where(usable[:, None], stats.num, 0.0)                  # (n, d)
    den = jnp.where(usable[:, None], stats.den, 0.0)                  # (n, K)
    num_total = jnp.sum(w[:, ch] * num, axis=0)                       # (d,)
    den_total = jnp.sum(w * den, axis=0)                              # (K,)
    den_j = den_total[ch]
    negative = jnp.any(usable & (stats.min_reward < 0))
    ok = (den_j > 0) & ~negative
    # with valid hyperparameters b(t) > 0, so without negative rewards den <= 0 means den == 0
    step = jnp.where(ok, num_total / jnp.where(ok, den_j, 1.0), 0.0)
    counted = ~usable if valid is None else valid & ~usable
    info = dict(
        negative_reward=negative,
        no_reward=~negative & jnp.any(den_total <= 0),
        nonfinite_rollouts=jnp.sum(counted),
        step_norm=jnp.linalg.norm(step),
    )
    return theta + step, info


def _resolve(env: Env, policy: Policy, config, rollout_sharding):
    """Step 1: the given config checked and resolved for this environment and policy (PoWER's
    as MCEM's, the rollout axis and chunk chosen)."""
    check_config(config)
    config = as_em_config(config)
    if policy.num_channels != env.num_rewards:
        raise ValueError(f"policy '{policy.name}' has {policy.num_channels} reward channel(s), "
                         f"environment '{env.name}' gives {env.num_rewards}")
    if config.covariance == "full" and env.num_rewards != 1:
        raise ValueError(f"algo.covariance = 'full' needs one reward channel; environment "
                         f"'{env.name}' gives {env.num_rewards} (use 'diag')")
    cfg = config.resolved(policy.n_params)
    if cfg.rollout_axis == "auto":
        cfg = cfg._replace(rollout_axis=auto_axis(env, cfg.rollouts))
    if cfg.chunk is None:        # rollouts sharded over devices are not chunked unasked
        cfg = cfg._replace(chunk=0 if rollout_sharding is not None else
                           auto_chunk(cfg.rollouts, policy.n_params))
    return cfg


def _draws(cfg, rollout_sharding):
    """Step 2: ``(prepare, base_sigma, reward_weights)``: an iteration's horizons ``T_i ~ a(T)``,
    exploration std and rollout keys; ``hparams.sigma`` as one std per parameter; ``b(t) = b0
    rho^t``, geometric (thesis eq 2.11) or uniform."""
    m, T_max = cfg.rollouts, cfg.T_max

    def base_sigma(state: EMState, hp: EMHParams):
        return jnp.broadcast_to(jnp.asarray(hp.sigma, state.theta.dtype), state.theta.shape)

    def prepare(state: EMState, key, hp: EMHParams):
        k_h, k_r = jax.random.split(key)
        if cfg.horizon == "fixed":
            horizons = jnp.full((m,), T_max - 1, jnp.int32)
        else:
            horizons = sample_horizons(k_h, m, hp.delta, T_max, cfg.truncation)
        keys = jax.random.split(k_r, m)
        shared = shared_keys(key, hp)
        worlds = None if shared is None else scenarios.cycled(shared, m)
        if rollout_sharding is not None:
            keys = jax.lax.with_sharding_constraint(keys, rollout_sharding)
            horizons = jax.lax.with_sharding_constraint(horizons, rollout_sharding)
            if worlds is not None:
                worlds = jax.lax.with_sharding_constraint(worlds, rollout_sharding)
        return horizons, base_sigma(state, hp), keys, shared, worlds

    def reward_weights(hp, dtype):
        if cfg.weights == "uniform":
            b0, rho = uniform_weights(T_max)
        else:
            b0, rho = geometric_weights(hp.gamma, hp.delta)
        return jnp.asarray(b0, dtype), jnp.asarray(rho, dtype)

    return prepare, base_sigma, reward_weights


def shared_keys(key, hp):
    """The ``K`` shared scenario keys of the iteration with update key ``key`` (``None``
    without ``env.randomize.scenarios``): drawn from the rollouts' key (:func:`_draws`)."""
    if not scenarios.count(hp.env):
        return None
    return scenarios.keys(jax.random.split(key)[1], hp.env)


def variance_mode(cfg) -> str:
    """The exploration variance's mode: ``covariance = "diag"`` is PoWER's adapted variance."""
    return "adapt" if cfg.covariance == "diag" else cfg.variance


def stats_form(cfg) -> str | None:
    """The :class:`~mcem_jax.core.statistics.Weighting` the rollouts carry: the weighting's form,
    or the episode sums alone for a full covariance (``None``: none)."""
    return cfg.weighting or ("episode" if cfg.covariance == "full" else None)


def _accelerations(env: Env, policy: Policy, cfg):
    """Step 3: the accelerations composed onto the EM step (:mod:`mcem_jax.methods.accel.base`):
    reuse, best-rollout selection, variance adaptation, the line search."""
    def evaluate_point(th, k, hp, shared=None):
        """A line-search point's mean return and steps (``ls_rollouts`` of ``ls_steps``; on
        the iteration's shared scenarios, cycled, when it has them)."""
        worlds = None if shared is None else scenarios.cycled(shared, cfg.ls_rollouts)
        v, st = evaluate(env, policy, th, k, hp.env, n=cfg.ls_rollouts, T=cfg.ls_steps,
                         rollout_axis=cfg.rollout_axis, scenario=worlds)
        return v, jnp.sum(st.steps)

    ch = policy.channel_of_param
    return chain(by_scenario.transform(cfg.weighting, cfg.elite_rule, ch),
                 reuse.transform(cfg.reuse, ch, cfg.elite_rule),
                 elite.transform(cfg.elite, cfg.elite_rule),
                 weighting.transform(cfg.weighting, ch, cfg.elite_rule),
                 variance.transform(variance_mode(cfg), ch),
                 covariance.transform(cfg.covariance),
                 ls.transform(cfg.line_search, evaluate_point, max_multiple=cfg.ls_max,
                              rollouts=cfg.ls_rollouts))


def _finish(cfg, accel, channel_of_param):
    """Step 4: ``finish(state, stats, horizons, sigma0, hp, ls_key) -> (state, Metrics)``, from
    the rollouts' statistics to the next state: the accelerations' ``before`` (the pool and
    its weights), the M-step, their ``after`` (the buffer's refill, the exploration scale,
    the line search when ``ls_key`` is given) and the metrics."""
    ch, m = channel_of_param, cfg.rollouts

    def finish(state: EMState, stats, horizons, sigma0, hp: EMHParams, ls_key, shared=None):
        e = accel.before(EStep(state, hp, stats, horizons, sigma0, ls_key, pool=stats,
                               pool_h=horizons, anchor=state.anchor, scenarios=shared,
                               extra={}))
        theta_em, info = m_step(state.theta, e.pool, e.pool_h, channel_of_param=ch,
                                valid=e.valid, weights=(e.w, e.usable), elite=cfg.elite,
                                elite_rule=cfg.elite_rule)
        e = accel.after(e._replace(theta_em=theta_em, info=info, theta=theta_em,
                                   buffer=state.buffer, scale=state.sigma_scale,
                                   chol=state.chol, rollouts=jnp.asarray(m, jnp.int32),
                                   env_steps=jnp.sum(stats.steps)))
        good = stats.finite
        explore_return = (jnp.sum(jnp.where(good, jnp.sum(stats.ret, -1), 0.0))
                          / jnp.maximum(jnp.sum(good), 1))
        metrics = Metrics(explore_return=explore_return, rollouts=e.rollouts,
                          env_steps=e.env_steps, step_norm=jnp.linalg.norm(e.theta - state.theta),
                          sigma=jnp.mean(sigma0 * state.sigma_scale),
                          negative_reward=info["negative_reward"], no_reward=info["no_reward"],
                          nonfinite_rollouts=info["nonfinite_rollouts"],
                          extra=dict(e.extra, mean_horizon=jnp.mean(horizons + 1.0),
                                     em_step_norm=info["step_norm"]))
        return EMState(e.theta, state.iteration + 1, e.scale, e.buffer, e.chol, e.anchor), metrics

    return finish


def _line_plan(cfg):
    """Step 5: the line search as a second plan, ``(ask_line, tell_line)``, for rollouts flown
    elsewhere (``None, None`` without one)."""
    if cfg.line_search == "off":
        return None, None

    def ask_line(state: EMState, told: EMState, key, hp: EMHParams) -> LinePlan:
        """The multiples ``theta_k + j D``, ``j = 0..ls_max``, of the EM step ``D`` that
        ``told`` (``tell``'s state) proposes, with the keys ``update(state, key, hp)``
        evaluates them with."""
        js = jnp.arange(cfg.ls_max + 1)
        direction = told.theta - state.theta
        ls_key = jax.random.fold_in(key, 1)
        shared = shared_keys(key, hp)
        return LinePlan(iteration=state.iteration,
                        points=state.theta + js[:, None].astype(state.theta.dtype) * direction,
                        keys=jax.vmap(lambda j: jax.random.fold_in(ls_key, j))(js),
                        rollouts=cfg.ls_rollouts, steps=cfg.ls_steps,
                        scenario_keys=None if shared is None else scenarios.cycled(
                            shared, cfg.ls_rollouts))

    def tell_line(state: EMState, told: EMState, line: LinePlan, returns, hp: EMHParams):
        """``told`` with ``theta`` at the multiple the update takes (the first local maximum
        of ``returns``, ``R(0) .. R(J)``), and the line search's metrics."""
        returns = jnp.asarray(returns, state.theta.dtype)
        best = ls.first_local_max(returns)
        return told._replace(theta=line.points[best]), dict(
            ls_multiple=best, ls_rollouts=jnp.asarray(line.points.shape[0] * line.rollouts),
            ls_gain=returns[best] - returns[0])

    return ask_line, tell_line


def make_em(env: Env, policy: Policy, config: EMConfig | PoWERConfig = EMConfig(),
            rollout_sharding=None) -> Algorithm:
    """``init(theta0) -> state`` and ``update(state, key, hparams) -> (state, Metrics)``.

    ``config``: an ``EMConfig`` (MCEM, or ``algo="power"``) or a ``PoWERConfig``; ``hparams``
    an ``EMHParams`` (or, for PoWER, a ``PoWERHParams``).

    ``update`` is a pure function (jit, vmap or shard it as you like); the
    rollouts, E-step, selection and M-step all happen inside it. ``rollout_sharding`` (a
    1-D ``NamedSharding``) lays the ``m`` rollouts of one update over its devices; the
    M-step's sums become all-reduces. Leave it ``None`` under a ``vmap`` (the training loop
    shards its (run, seed) axis instead).

    The steps: the config resolved (:func:`_resolve`), the iteration's draws and weights
    (:func:`_draws`), the accelerations (:func:`_accelerations`), the step from statistics
    to state (:func:`_finish`) and the line search as a plan (:func:`_line_plan`); the
    update, ask and tell below only join them.
    """
    cfg = _resolve(env, policy, config, rollout_sharding)
    T_max, N = cfg.T_max, cfg.reuse
    d, K, ch = policy.n_params, env.num_rewards, policy.channel_of_param
    prepare, base_sigma, reward_weights = _draws(cfg, rollout_sharding)
    finish = _finish(cfg, _accelerations(env, policy, cfg), ch)
    ask_line, tell_line = _line_plan(cfg)

    def init(theta0) -> EMState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        if theta.shape != (d,):
            raise ValueError(f"theta0 must have shape ({d},), got {theta.shape}")
        return EMState(theta, jnp.zeros((), jnp.int32), jnp.ones((d,), theta.dtype),
                       reuse.empty(N, d, K, theta.dtype, weighting=weighting_zero(theta.dtype)),
                       jnp.eye(d, dtype=theta.dtype) if full else None,
                       jnp.full((K,), jnp.nan, theta.dtype) if cfg.weighting == "step" else None)

    second_moment = variance_mode(cfg) == "adapt"
    full = cfg.covariance == "full"

    def weighting_zero(dtype):
        return init_weighting(stats_form(cfg), d, K, dtype, second_moment=second_moment)

    def reducer(state: EMState, hp: EMHParams):
        """What a rollout is folded into: its E-step statistics (mcem_jax.core.statistics)."""
        b0, rho = reward_weights(hp, state.theta.dtype)
        return em_reducer(b0, rho, ch, d, K, state.theta.dtype, second_moment=second_moment,
                          weighting=stats_form(cfg), anchor=state.anchor)

    def drawn(state: EMState, keys, sigma0):
        """The exploration a full covariance draws, ``sigma * (L z)`` ``(m, 1, d)`` (None:
        the rollouts draw their own, ``sigma * s_k * z``)."""
        if not full:
            return None
        z = exploration(keys, jnp.ones_like(sigma0), T_max=T_max, per_episode=True)
        return sigma0 * jnp.einsum("ij,mtj->mti", state.chol, z)

    def update(state: EMState, key, hp: EMHParams):
        horizons, sigma0, keys, shared, worlds = prepare(state, key, hp)
        stats, _ = rollouts(env, policy, state.theta, sigma0 * state.sigma_scale, horizons, keys,
                            hp.env, reducer(state, hp), T_max=T_max,
                            per_episode=cfg.exploration == "episode", rng_block=cfg.rng_block,
                            rollout_axis=cfg.rollout_axis, narrow=cfg.narrow, chunk=cfg.chunk,
                            **({"eps": drawn(state, keys, sigma0)} if full else {}),
                            **({"scenario": worlds} if worlds is not None else {}))
        return finish(state, stats, horizons, sigma0, hp, jax.random.fold_in(key, 1), shared)

    def ask(state: EMState, key, hp: EMHParams) -> Plan:
        """The rollouts ``update(state, key, hp)`` would fly, as arrays (:class:`Plan`)."""
        horizons, sigma0, keys, shared, worlds = prepare(state, key, hp)
        eps = drawn(state, keys, sigma0)
        if eps is None:
            eps = exploration(keys, sigma0 * state.sigma_scale, T_max=T_max,
                              per_episode=cfg.exploration == "episode", rng_block=cfg.rng_block)
        return Plan(iteration=state.iteration, theta=state.theta, horizons=horizons, eps=eps,
                    keys=keys, steps=T_max, key=key,
                    models=models(keys if worlds is None else worlds, hp.env),
                    scenario=None if worlds is None else scenarios.groups(cfg.rollouts,
                                                                          shared.shape[0]),
                    scenario_keys=worlds)

    def tell(state: EMState, plan: Plan, results: Results, hp: EMHParams):
        """``update``'s second half on rollouts flown elsewhere: ``(state, Metrics)``; with a
        line search, the state's ``theta`` is the EM step's point, for ``ask_line``."""
        b0, rho = reward_weights(hp, state.theta.dtype)
        stats = stats_from_steps(plan.eps, plan.horizons, results, b0, rho, ch, K,
                                 second_moment=second_moment, weighting=stats_form(cfg),
                                 anchor=state.anchor)
        return finish(state, stats, plan.horizons, base_sigma(state, hp), hp, None)

    return Algorithm(init, update, config, ask=ask, tell=tell, ask_line=ask_line,
                     tell_line=tell_line, reducer=reducer)


# ---------------------------------------------------------------------------------------------
# The two methods as configs see them (mcem_jax.core.base.Method)

def _choice(name, default, choices, help_):
    return Option("str", default, help_, choices=tuple(choices))


def _shared_options() -> dict[str, Option]:
    """The keys MCEM and PoWER share: rollouts, exploration and the accelerations."""
    return {
        "rollouts": Option("int", 50, "m, exploring rollouts per iteration",
                           check=positive_int("algo.rollouts")),
        "sigma": Option("floats", 1.0, "exploration std per parameter (a number is broadcast)"),
        **selection_options(),
        "exploration": _choice("exploration", "step", EXPLORATIONS,
                               "eps drawn every step, or once per rollout"),
        "line_search": _choice("line_search", "off", ls.MODES, "line search along the EM step"),
        "ls_rollouts": Option("int", 10, "rollouts per line-search evaluation",
                              check=positive_int("algo.ls_rollouts")),
        "ls_max": Option("int", 10, "largest multiple of the EM step tried",
                         check=positive_int("algo.ls_max")),
        "ls_steps": Option("int", 0, "steps per line-search rollout (0: the horizon)",
                           check=positive_int("algo.ls_steps", 0)),
        "reuse": Option("int", 0, "best past rollouts kept and reused",
                        check=positive_int("algo.reuse", 0)),
        "variance": _choice("variance", "constant", variance.MODES, "exploration variance"),
        "sigma_decay": Option("float", 1.0, "variance = schedule: s_k = decay^k"),
        "sigma_band": Option("floats", [0.1, 10.0], "[lo, hi] clip of the scale s_k"),
        "score": _choice("score", "auto", ("auto",) + RULES,
                         "how rollouts are ranked for selection and reuse (auto: MCEM "
                         "per_step, PoWER return; detrended: per step, horizon-corrected)"),
        "rng_block": Option("int", None, "draw random numbers this many steps at a time (0: "
                            "per step; unset: the engine's, min(T_max, 50))",
                            check=lambda v: v is None or positive_int("algo.rng_block", 0)(v)),
        "rollout_axis": _choice("rollout_axis", "auto", ("auto",) + tuple(ROLLOUT_AXES),
                                "where the rollouts sit in a step's arrays (speed only; auto: "
                                "the environment's)"),
        "narrow": Option("bool", False, "once at most a quarter of the rollouts are live, they "
                         "go on in a narrower batch (pays when most rollouts end long before "
                         "T_max; a second rollout loop to compile)"),
        "chunk": Option("int", None, "fly the rollouts in batches of at most this many, one "
                        "after another (0: one batch; unset: the engine's, batches of at most "
                        "2^19 / d rollouts on a CPU; speed only)",
                        check=lambda v: v is None or positive_int("algo.chunk", 0)(v)),
        **weighting_options(),
    }


# the documented starting points of algo.kl_bound (docs/guide.md, "Rewards of any scale"): the
# episode form's (PoWER, REPS) and the step form's (MCEM), whose bound is spread over every
# reward event rather than over the rollouts; chosen on the synthetic problem from 0.25 .. 4
KL_BOUND_DEFAULT = 1.0
KL_BOUND_STEP_DEFAULT = 2.0


def weighting_options() -> dict[str, Option]:
    """``kl_bound`` and ``kl_form``: the KL-bounded weighting (accel/weighting.py)."""
    return {
        "kl_bound": Option("float", 0.0, "KL bound eps of the rewards' weighting (0: off, "
                           "rewards read as probabilities; the documented defaults: "
                           f"{KL_BOUND_DEFAULT} for PoWER, {KL_BOUND_STEP_DEFAULT} for MCEM)",
                           check=in_range("algo.kl_bound", 0)),
        "kl_form": _choice("kl_form", "auto", ("auto",) + weighting.FORMS,
                           "weigh whole rollouts by their score (episode) or each reward "
                           "event (step); auto: PoWER episode, MCEM step"),
    }


MCEM_ONLY = ("T_max", "gamma", "delta", "truncation")


def _mcem_options() -> dict[str, Option]:
    return {
        **_shared_options(),
        "T_max": Option("int", 100, "longest rollout (steps; default: the episode length)",
                        check=positive_int("algo.T_max"), env_default="episode_length"),
        "gamma": Option("float", 0.95, "reward weights b(t) = (1 - gamma/delta)(gamma/delta)^t"),
        "delta": Option("float", 0.99, "horizon prior a(T) = (1 - delta) delta^T"),
        "truncation": _choice("truncation", "renormalise", TRUNCATIONS,
                              "how a(T) is cut at T_max"),
        "horizon": _choice("horizon", "auto", ("auto", "geometric", "fixed"),
                           "the horizon prior (auto: geometric)"),
        "weights": _choice("weights", "auto", ("auto", "geometric", "uniform"),
                           "the reward weights (auto: geometric)"),
    }


def _covariance_option(default: str) -> dict[str, Option]:
    return {"covariance": _choice("covariance", default, COVARIANCES,
                                  "exploration adapted from the weighted rollouts: diag "
                                  "(PoWER's variance) or full (PI2-CMA; exploration = "
                                  "episode)")}


def _power_options() -> dict[str, Option]:
    return {**_shared_options(), **_covariance_option("none"),
            "H": Option("int", 100, "steps per rollout (default: the episode length)",
                          check=positive_int("algo.H"), env_default="episode_length")}


def kl_settings(v: dict, mcem: bool):
    """``(weighting form or None, hparams' kl_bound or None)`` from ``kl_bound``/``kl_form``."""
    if not v["kl_bound"]:
        return None, None
    form = v["kl_form"] if v["kl_form"] != "auto" else ("step" if mcem else "episode")
    return form, float(v["kl_bound"])


def _statics(v: dict, elite: int) -> dict:
    keys = ("rollouts", "exploration", "line_search", "ls_rollouts", "ls_max", "ls_steps",
            "reuse", "variance", "rng_block", "rollout_axis", "narrow", "chunk")
    return dict({k: v[k] for k in keys}, elite=elite,
                elite_rule=None if v["score"] == "auto" else v["score"])


def _build_mcem(v: dict, ctx: BuildContext):
    elite = resolve_elite(v)
    form, bound = kl_settings(v, mcem=True)
    config = EMConfig(algo="mcem", T_max=v["T_max"], truncation=v["truncation"],
                      horizon=None if v["horizon"] == "auto" else v["horizon"],
                      weights=None if v["weights"] == "auto" else v["weights"],
                      weighting=form, **_statics(v, elite))
    hparams = EMHParams(gamma=v["gamma"], delta=v["delta"],
                        sigma=param_vector("algo.sigma", v["sigma"], ctx.n_params),
                        env=ctx.env_params, sigma_decay=v["sigma_decay"],
                        sigma_band=np.asarray(v["sigma_band"], np.float64), kl_bound=bound)
    return config, hparams


def _power_hparams(v: dict, ctx: BuildContext, bound):
    return PoWERHParams(sigma=param_vector("algo.sigma", v["sigma"], ctx.n_params),
                        env=ctx.env_params, sigma_decay=v.get("sigma_decay"),
                        sigma_band=np.asarray(v["sigma_band"], np.float64), kl_bound=bound)


def _build_power(v: dict, ctx: BuildContext):
    form, bound = kl_settings(v, mcem=False)
    config = PoWERConfig(H=v["H"], weighting=form, covariance=v["covariance"],
                         **_statics(v, resolve_elite(v)))
    return config, _power_hparams(v, ctx, bound)


def _rewards_are_probabilities(config) -> bool:
    """MCEM and PoWER read rewards as probabilities unless the KL-bounded weighting is on."""
    return as_em_config(config).weighting is None


def update_steps(config) -> int:
    """Most environment steps of one update: ``m`` rollouts of the horizon, and the line
    search's ``(J + 1) n`` evaluation rollouts of ``ls_steps``."""
    cfg = as_em_config(config).resolved()
    ls_steps = 0 if cfg.line_search == "off" else (cfg.ls_max + 1) * cfg.ls_rollouts * cfg.ls_steps
    return cfg.rollouts * cfg.T_max + ls_steps


MCEM = register_method(Method(
    name="mcem", scenarios="groups",
    config_type=EMConfig, hparams_type=EMHParams, options=_mcem_options(),
    build=_build_mcem, make=make_em, accepts=("H", "covariance"), steps=update_steps,
    nonnegative_rewards=_rewards_are_probabilities,
    doc="Monte Carlo EM: geometric horizons a(T), reward weights b(t) (Vlassis et al. 2009); "
        "accepts PoWER's H and covariance so one config holds both, and reads neither"))
POWER = register_method(Method(
    name="power", scenarios="groups",
    config_type=PoWERConfig, hparams_type=PoWERHParams, options=_power_options(),
    build=_build_power, make=make_em, accepts=MCEM_ONLY, steps=update_steps,
    nonnegative_rewards=_rewards_are_probabilities,
    doc="PoWER: H-step rollouts, reward-to-go weights (Kober & Peters 2008); accepts MCEM's "
        "T_max, gamma, delta and truncation so one config holds both, and reads none of them"))
