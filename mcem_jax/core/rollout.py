"""Rollouts: ``m`` episodes of ``T_max`` steps, a ``lax.scan`` over a ``vmap`` of the step.

Variable horizons are masks: step ``t`` of rollout ``i`` counts while
``t <= T_i`` and the episode has not ended (a step that reports ``done``
counts, the ones after it do not). Without a per-step trajectory the loop stops once no
rollout of the batch is live (checked every ``STOP_CHECK`` (25) steps or every block), so a
batch costs about its longest live rollout, not ``T_max``; the numbers are the same. Random
numbers are keyed by ``fold_in(key, t)``, so the first steps of a rollout do not depend on
``T_max``.

:func:`rollout` runs one episode; :func:`rollouts` runs ``m`` with the same per-rollout
functions, vmapped step by step. ``rollout_axis`` places the batch in every array of a step:
``"first"`` (the default, what ``vmap`` of a whole rollout gives: ``(m, n)`` states) or
``"last"`` (``(n, m)``: each state component a contiguous row over the rollouts, which XLA:CPU
vectorises better for a small state at large ``m``; docs/benchmarks.md). The layout changes no
number beyond float rounding, only speed; so does ``Env.unroll``, the steps an iteration of the
loop over a block's steps (:func:`steps_per_iteration`; XLA fuses across them: fewer kernels a
step, docs/formulations.md).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax.core.environment import Env, as_reward_vector

from .base import Reducer, Step
from .normalize import split
from .policies import Policy
from .randomize import draw, is_randomized, model_key
from .statistics import returns_reducer

# without a trajectory, the loop over steps checks every STOP_CHECK steps (or every block of
# rng_block steps) whether any rollout is still live, and stops when none is
STOP_CHECK = 25


class Trajectory(NamedTuple):
    """Per-step record of a rollout (only built when asked for; O(T_max) memory)."""

    obs: jax.Array      # (T_max, obs_size)  observation the action was taken from
    action: jax.Array   # (T_max, action_size)
    eps: jax.Array      # (T_max, d)
    reward: jax.Array   # (T_max, K)
    mask: jax.Array     # (T_max,)


def _mapper(axis: int | None):
    """Identity for one rollout (``axis=None``), else ``vmap`` over the arguments flagged in
    ``batched``, with the rollouts' axis at ``axis`` of every array in and out (or at
    ``out_axis`` of the outputs)."""
    def bmap(f, batched, out_axis=None):
        if axis is None:
            return f
        return jax.vmap(f, in_axes=tuple(axis if b else None for b in batched),
                        out_axes=axis if out_axis is None else out_axis)
    return bmap


# The random numbers of a rollout, derived from its key; the rollout loop and :func:`exploration`
# (ask/tell's plan) both use these, so a plan's exploration is the one the loop draws.
def _rollout_keys(key):
    """``(k_reset, k_eps, k_steps)``: the start, a per-episode draw, and the steps' keys."""
    return jax.random.split(key, 3)


def _step_keys(k_steps, t):
    """``(k_explore, k_env)`` of step ``t`` (``rng_block = 0``)."""
    return jax.random.split(jax.random.fold_in(k_steps, t))


def _block_keys(k_steps, j):
    """``(k_explore, k_env)`` of block ``j`` (``rng_block > 0``)."""
    return tuple(jax.random.split(jax.random.fold_in(k_steps, j)))


def _eps(k, sigma, shape, d, dtype):
    return sigma * jax.random.normal(k, shape + (d,), dtype)


def exploration(keys, sigma, *, T_max: int, per_episode: bool = False, rng_block: int = 0):
    """The exploration ``eps`` that :func:`rollouts` with these ``keys`` (one per rollout)
    draws: ``(m, T_max, d)``, ``eps[i, t]`` added to ``theta`` at step ``t``, or ``(m, 1, d)``
    with ``per_episode`` (one draw per rollout). O(m T_max d) memory: the rollout loop itself
    never holds it."""
    d = sigma.shape[-1]
    dtype = sigma.dtype
    B = min(rng_block, T_max) if rng_block else 0

    def one(key):
        _, k_eps, k_steps = _rollout_keys(key)
        if per_episode:
            return _eps(k_eps, sigma, (1,), d, dtype)
        if not B:
            return jax.vmap(lambda t: _eps(_step_keys(k_steps, t)[0], sigma, (), d, dtype))(
                jnp.arange(T_max))
        n_blocks = -(-T_max // B)
        blocks = jax.vmap(lambda j: _eps(_block_keys(k_steps, j)[0], sigma, (B,), d, dtype))(
            jnp.arange(n_blocks))
        return blocks.reshape(n_blocks * B, d)[:T_max]
    return jax.vmap(one)(keys)


def _run(env: Env, policy: Policy, theta, sigma, horizon, key, env_params, reducer: Reducer,
         axis, *, T_max: int, per_episode: bool = False, explore: bool = True,
         trajectory: bool = False, rng_block: int = 0, stop_early: bool = True, eps=None,
         narrow: bool = False, scenario=None):
    """The rollout program: one loop over blocks of steps, each step folded into ``reducer``.
    Its per-rollout functions run as they are for one rollout (``axis=None``) or vmapped
    over a batch on ``axis`` (``horizon`` and ``key`` carry it).

    Blocks are ``rng_block`` steps whose random numbers are drawn at once, or (``rng_block =
    0``) ``STOP_CHECK`` steps drawing theirs step by step (the whole horizon when the loop
    does not stop early). The blocks run while any rollout is live (``stop_early`` without a
    trajectory) or all of them (a ``scan``, which also stacks the trajectory). ``eps`` (per
    rollout ``(S, d)``, ``S`` is ``T_max`` or 1): the exploration given, not drawn.

    ``narrow`` (a batch that stops early, of 3 blocks or more and at least 16 rollouts): once
    at most ``w`` (about ``m / NARROW``, a multiple of 8) rollouts are live at a block's start,
    they go on in a batch of ``w``, so the steps after that cost what a batch of ``w`` costs.
    The same numbers to float rounding: every rollout's stream depends only on its key and
    step, but XLA may round a narrower batch's arithmetic differently (the synthetic problem's
    are bit for bit, RobBa's are not). A second loop to compile.

    ``scenario`` (per rollout a key, or ``None``): the rollout's start, model and environment
    noise come from it, its exploration from ``key`` (shared scenarios,
    :mod:`mcem_jax.core.scenarios`): rollouts with one scenario key differ only by their
    exploration. Without it, ``key`` gives all of them."""
    bmap = _mapper(axis)
    d, K = policy.n_params, env.num_rewards
    dtype = jnp.result_type(theta)
    B = min(rng_block, T_max) if rng_block and eps is None else 0
    norm, env_params = split(env_params)       # observations normalised (mcem_jax.core.normalize)
    seen = (lambda obs: obs) if norm is None else norm.apply
    drawn_models = is_randomized(env_params)   # a model per rollout (mcem_jax.core.randomize)
    model = lambda params: params if drawn_models else env_params   # the rollout's model
    early = stop_early and not trajectory
    L = B or (min(STOP_CHECK, T_max) if early else T_max)     # steps per block
    n_blocks = -(-T_max // L)

    paired = scenario is not None

    def step_keys(k_steps, t):
        if not paired:
            return _step_keys(k_steps, t)
        return _step_keys(k_steps[0], t)[0], _step_keys(k_steps[1], t)[1]

    def block_keys(k_steps, j):
        if not paired:
            return _block_keys(k_steps, j)
        return _block_keys(k_steps[0], j)[0], _block_keys(k_steps[1], j)[1]

    def start(key, given, scen):
        k_reset, k_eps, k_steps = _rollout_keys(key)
        world = key
        if paired:              # the start, model and noise of the scenario; own exploration
            world = scen
            k_reset, _, k_world = _rollout_keys(scen)
            k_steps = (k_steps, k_world)
        params = draw(model_key(world), env_params) if drawn_models else None
        state, obs = env.reset(k_reset, model(params))
        eps_episode = _eps(k_eps, sigma, (), d, dtype) if given is None else given
        return (state, obs, jnp.ones((), bool), reducer.init()), k_steps, eps_episode, params

    def explore_eps(k_explore, eps_episode, shape=(), t=None):
        if eps is not None:             # a plan's exploration, step t's (or the episode's)
            return eps_episode[jnp.minimum(t, eps_episode.shape[0] - 1)]
        if not explore:
            return jnp.zeros(shape + (d,), dtype)
        if per_episode:
            return jnp.broadcast_to(eps_episode, shape + (d,))
        return _eps(k_explore, sigma, shape, d, dtype)

    def block_draws(keys, eps_episode, params):
        k_e, k_s = keys
        drawn, noise = explore_eps(k_e, eps_episode, (B,)), jax.random.split(k_s, B)
        if env.noise is not None:       # the block's noise in one batch: no draw left in a step
            noise = jax.vmap(env.noise, (0, None))(noise, model(params))
        return drawn, noise

    def body(carry, t, horizon, k_steps, eps_episode, drawn, params):
        state, obs, alive, acc = carry
        params = model(params)
        if drawn is None:
            k_explore, k_env = step_keys(k_steps, t)
            e = explore_eps(k_explore, eps_episode, t=t)
        else:
            e, k_env = drawn          # a key, or with env.noise that key's draws
        action = policy.apply(theta + e, seen(obs))
        step = env.step_noise if drawn is not None and env.noise is not None else env.step
        state, next_obs, reward, done = step(state, action, k_env, params)
        reward = as_reward_vector(reward, K)
        mask = alive & (t <= horizon) & (t < T_max)      # blocks may pad past T_max
        acc = reducer.step(acc, Step(t, obs, action, e, reward, mask,
                                     jnp.all(jnp.isfinite(next_obs)),
                                     env.step_score(state, reward, params)))
        alive = alive & ~(mask & done)
        out = Trajectory(obs, action, e, reward, mask) if trajectory else None
        return (state, next_obs, alive, acc), out

    carry, k_steps, eps_episode, models = bmap(start, (True, True, True))(key, eps, scenario)
    step_fn = bmap(body, (True, False, True, True, True, B > 0, True))
    next_keys = bmap(block_keys, (True, False))
    # a block's draws have its B steps first, for the inner scan to slice them
    draws = bmap(block_draws, (True, True, True), out_axis=1 if axis == 0 else -1)

    width = lambda horizon: horizon.shape[axis] if axis is not None else 1   # rollouts

    def blocks(lanes):
        """``(block, live, live_lanes)`` of the rollouts ``lanes = (horizon, k_steps,
        eps_episode, models)``: one block of steps, whether any of them has a step left, and
        which of them have one (at the block's first step or later)."""
        horizon, k_steps, eps_episode, models = lanes
        unroll = min(steps_per_iteration(env, width(horizon)), L)

        # the step index rides in the carry (``xs=None``): an ``arange(T_max)`` of inputs
        # would be the one buffer that grows with the horizon
        def counted(c, drawn):
            inner, t = c
            inner, out = step_fn(inner, t, horizon, k_steps, eps_episode, drawn, models)
            return (inner, t + 1), out

        # block j's keys ride in the carry, computed at the end of block j - 1: a loop carry
        # is materialised, so XLA cannot fuse (and recompute) their derivation into every draw
        def block(c, _):
            (carry, keys), j = c
            xs = draws(keys, eps_episode, models) if B else None
            (carry, _), out = jax.lax.scan(counted, (carry, j * L), xs, length=L,
                                           unroll=unroll)
            return ((carry, next_keys(k_steps, j + 1) if B else None), j + 1), out

        def live_lanes(c):
            (carry, _), j = c
            return carry[2] & (j * L <= horizon)

        def live(c):
            """Whether any rollout still has a step to take at the block's first step or
            later (the keys of step t do not depend on the blocks run, so the numbers are
            the same)."""
            return (c[1] * L < T_max) & jnp.any(live_lanes(c))
        return block, live, live_lanes

    lanes = (horizon, k_steps, eps_episode, models)
    block, live, live_lanes = blocks(lanes)
    t0 = jnp.zeros((), jnp.int32)
    start_c = ((carry, next_keys(k_steps, t0) if B else None), t0)
    if not early:
        (((*_, acc), _), _), traj = jax.lax.scan(block, start_c, None, length=n_blocks)
        if traj is not None:
            traj = jax.tree.map(lambda x: x.reshape((n_blocks * L,) + x.shape[2:])[:T_max],
                                traj)
        return bmap(reducer.done, (True,))(acc), traj
    m = width(horizon)
    # a multiple of 8 rollouts (XLA:CPU's vector loops then have no remainder to run)
    w = 8 * -(-m // (8 * NARROW))
    if not narrow or n_blocks < 3 or 2 * w > m:
        (((*_, acc), _), _) = jax.lax.while_loop(live, lambda c: block(c, None)[0], start_c)
        return bmap(reducer.done, (True,))(acc), None

    # narrowing: once at most w rollouts are live at a block's start, those go on alone in a
    # batch of w (with dead ones to fill it), and every rollout's sums go back to its place:
    # each takes the steps and random numbers it would have taken in the whole batch
    wide = lambda c: live(c) & (jnp.sum(live_lanes(c)) > w)
    c = jax.lax.while_loop(wide, lambda c: block(c, None)[0], start_c)
    lanes_w = jnp.argsort(~live_lanes(c), stable=True)[:w]          # the live ones first
    taken = lambda tree: jax.tree.map(lambda x: jnp.take(x, lanes_w, axis=axis), tree)
    narrow_block, narrow_live, _ = blocks(taken(lanes))
    ((inner, keys), j) = c
    ((inner_w, _), _) = jax.lax.while_loop(narrow_live, lambda c: narrow_block(c, None)[0],
                                           ((taken(inner), taken(keys)), j))
    put = (lambda x, y: x.at[lanes_w].set(y)) if axis == 0 else \
        (lambda x, y: x.at[..., lanes_w].set(y))
    acc = jax.tree.map(put, inner[3], inner_w[3])
    return bmap(reducer.done, (True,))(acc), None


def rollout(env: Env, policy: Policy, theta, sigma, horizon, key, env_params, reducer=None, *,
            T_max: int, per_episode: bool = False, explore: bool = True,
            trajectory: bool = False, rng_block: int = 0, stop_early: bool = True):
    """One rollout of horizon ``horizon`` (``horizon + 1`` steps) under ``theta + eps_t``.

    Returns ``(reducer's output, Trajectory | None)``: every step is folded into ``reducer``
    (a :class:`mcem_jax.core.base.Reducer`; default :func:`mcem_jax.core.statistics.returns_reducer`,
    the return), e.g. the E-step's :func:`mcem_jax.core.statistics.em_reducer`.

    Random numbers: with ``rng_block = 0`` step ``t`` derives its keys as
    ``split(fold_in(k, t))`` (five threefry hashes a step with ``d = 2``). With
    ``rng_block = B`` the steps run in blocks of ``B``: block ``j`` draws the exploration of
    its ``B`` steps and their ``B`` environment keys at once from ``fold_in(k, j)`` (three
    hashes a step), and an environment with ``noise`` (see :mod:`mcem_jax.envs.base`) has its
    ``B`` steps' noise drawn from those keys in the same batch; memory ``O(B)``, still flat in
    ``T_max``. Same distribution, another stream, so other numbers than ``rng_block = 0``.

    ``stop_early`` (default) ends the loop once the rollout has ended (without a trajectory);
    ``False`` always runs ``T_max`` steps, for comparison: the numbers are the same.
    """
    return _run(env, policy, theta, sigma, horizon, key, env_params,
                _default(reducer, env, theta), None, T_max=T_max, per_episode=per_episode,
                explore=explore, trajectory=trajectory, rng_block=rng_block,
                stop_early=stop_early)


def _default(reducer, env, theta):
    return returns_reducer(env.num_rewards, jnp.result_type(theta)) if reducer is None else reducer


ROLLOUT_AXES = {"first": 0, "last": -1}

NARROW = 4                 # a narrowed batch keeps 1 / NARROW of the rollouts (docs/benchmarks.md)
BLOCK = 50                 # the engine's block of random draws, in steps (docs/benchmarks.md)
BLOCK_VALUES = 1 << 21     # ... at most this many rollout-steps in one block
BLOCK_EPS = 1 << 24        # ... and at most this many exploration values (64 MiB of float32)


def auto_block(T_max: int, m: int, d: int = 1) -> int:
    """The engine's ``rng_block``: ``min(T_max, 50)`` steps, fewer when ``m`` rollouts of that
    many steps would exceed ``2^21`` rollout-steps or their exploration of ``d`` parameters
    ``2^24`` values (the block's draws are held at once; the second bound binds only for large
    policies: ``d = 12``, ``m = 4096`` still take 50)."""
    return max(1, min(T_max, BLOCK, BLOCK_VALUES // max(m, 1), BLOCK_EPS // max(m * d, 1)))


CHUNK_VALUES = 1 << 19     # a chunk of rollouts holds at most this many values of d (2 MiB)


def auto_chunk(m: int, d: int, backend: str | None = None) -> int:
    """The engine's ``chunk`` for ``m`` rollouts of a ``d``-parameter policy: on a CPU,
    batches of at most ``max(8, 2^19 // d)`` rollouts when ``m`` is more, so that a step's
    ``(rollouts, d)`` arrays (exploration, parameters, sums) stay in cache; else ``0`` (one
    batch). Policies of the thesis's sizes are never chunked (``d = 12``: up to 43690
    rollouts in one batch). docs/bench_results.md's scaling table has one batch beside."""
    if (backend or jax.default_backend()) != "cpu":
        return 0
    c = max(8, CHUNK_VALUES // max(d, 1))
    return c if c < m else 0


def steps_per_iteration(env: Env, m: int) -> int:
    """The steps an iteration of the loop over a block's steps runs for a batch of ``m``:
    ``env.unroll`` from ``env.unroll_from`` rollouts on, else 1."""
    return env.unroll if m >= env.unroll_from else 1


def auto_axis(env: Env, m: int) -> str:
    """The engine's ``rollout_axis`` for ``m`` rollouts of ``env`` (``Env.rollouts_last``)."""
    return "last" if env.rollouts_last and m >= env.rollouts_last else "first"


def rollouts(env, policy, theta, sigma, horizons, keys, env_params, reducer=None, *,
             rollout_axis: str = "first", chunk: int = 0, **static):
    """``m`` rollouts, one per ``(horizons[i], keys[i])``: :func:`rollout`'s numbers, every
    step vmapped over the batch, which sits on ``rollout_axis`` (``"first"`` or ``"last"``)
    of the arrays inside the loop. Results have the rollouts first (``(m, ...)``), like
    ``vmap(rollout)``.

    ``chunk`` (``0 < chunk < m``): the batch flown as ``ceil(m / chunk)`` batches of at most
    ``chunk`` rollouts one after another (a ``lax.map``; the last padded with rollouts that
    take no step), so a step's arrays stay small enough for the CPU's caches (:func:`auto_chunk`).
    Each rollout's numbers depend only on its key, so they are the same to float rounding.

    ``scenario`` (``(m,)`` keys): rollout ``i``'s start, model and noise from ``scenario[i]``,
    its exploration from ``keys[i]`` (:func:`_run`)."""
    if rollout_axis not in ROLLOUT_AXES:
        raise ValueError(f"rollout_axis must be one of {tuple(ROLLOUT_AXES)}, "
                         f"got {rollout_axis!r}")
    m = horizons.shape[0]
    if 0 < chunk < m:
        n = -(-m // chunk)
        c = -(-m // n)                               # n batches of c, padding < n rollouts
        pad = n * c - m

        def batches(x, fill=None):
            if pad:
                extra = (x[:pad] if fill is None
                         else jnp.full((pad,) + x.shape[1:], fill, x.dtype))
                x = jnp.concatenate([x, extra])
            return x.reshape((n, c) + x.shape[1:])

        eps = static.pop("eps", None)
        scen = static.pop("scenario", None)
        xs = (batches(horizons, -1), batches(keys), None if eps is None else batches(eps),
              None if scen is None else batches(scen))
        one = lambda x: rollouts(env, policy, theta, sigma, x[0], x[1], env_params, reducer,
                                 rollout_axis=rollout_axis, eps=x[2], scenario=x[3], **static)
        out = jax.lax.map(one, xs)
        return jax.tree.map(lambda x: x.reshape((n * c,) + x.shape[2:])[:m], out)
    axis = ROLLOUT_AXES[rollout_axis]
    if static.get("eps") is not None and axis == -1:
        static["eps"] = jnp.moveaxis(static["eps"], 0, -1)
    stats, traj = _run(env, policy, theta, sigma, horizons, keys, env_params,
                       _default(reducer, env, theta), axis, **static)
    # the scan stacks the steps on a new axis 0: a trajectory's batch sits at 1 (or last)
    first = lambda a: lambda x: jnp.moveaxis(x, a, 0)
    return (jax.tree.map(first(axis), stats),
            jax.tree.map(first(1 if axis == 0 else -1), traj))


def candidates(env: Env, policy: Policy, params, keys, env_params, *, T: int):
    """Candidate ``k``'s parameters ``params[k]`` flown once for ``T`` steps without
    exploration, with ``keys[k]`` (the black-box methods' fitness): their ``Returns``
    ``(K, ...)``. One key (``keys.shape == ()``) is every candidate's: common random numbers,
    drawn once for the batch (the same numbers as that key broadcast to every candidate, whose
    fused derivation XLA:CPU compiles for many seconds)."""
    fly = lambda th, k: rollout(env, policy, th, jnp.zeros_like(th), jnp.int32(T - 1), k,
                                env_params, T_max=T, explore=False)[0]
    return jax.vmap(fly, in_axes=(0, 0 if keys.shape else None))(params, keys)


def evaluate(env: Env, policy: Policy, theta, key, env_params, *, n: int, T: int,
             rollout_axis: str = "first", scenario=None):
    """Mean undiscounted score of ``n`` rollouts of ``T`` steps without exploration.

    The score is the environment's ``score`` (the reward channels summed when it has none).
    ``scenario`` (``(n,)`` keys): rollout ``r`` flies that shared scenario (:func:`_run`).
    """
    keys = jax.random.split(key, n)
    horizons = jnp.full((n,), T - 1, jnp.int32)
    stats, _ = rollouts(env, policy, theta, jnp.zeros_like(theta), horizons, keys, env_params,
                        T_max=T, explore=False, rollout_axis=rollout_axis, scenario=scenario)
    return jnp.mean(stats.score), stats
