"""The compiled flyer of the training loop (:mod:`mcem_jax.training.loop`): every (run, seed)
member placed over the devices (:func:`_place`), and one program of up to ``K`` iterations
(evaluate ``theta_k``, then update it) in a ``lax.fori_loop`` (:func:`_iterations`),
compiled ahead of time with its memory checked and kept by the program cache
(:func:`_compiled`). The iteration's keys (:func:`iteration_keys`) and the seeds' keys
(:func:`seed_keys`) are the ones every loop shares: gymnasium's and sessions' too.
"""

from __future__ import annotations

import functools
import sys
from typing import Any, NamedTuple

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from mcem_jax.core import prng
from mcem_jax.core.base import Metrics
from mcem_jax.core.normalize import flown_params, stacked_norm
from mcem_jax.core.randomize import nominal
from mcem_jax.core.rollout import evaluate
from mcem_jax.training import cache, resources
from mcem_jax.training.run import Run, update_steps


def iteration_keys(seed_key, iteration):
    """``(evaluation key, update key)`` of an iteration: ``split(fold_in(seed_key, k))``, the
    one rule the compiled loop, the gymnasium loop and sessions share."""
    return jax.random.split(jax.random.fold_in(seed_key, iteration))


def make_step(run: Run):
    """``(alg, step)``: ``step(state, seed_key, iteration, hparams) -> (state, metrics)``
    evaluates ``theta_k``, then updates it; the iteration's key is
    ``fold_in(seed_key, iteration)``."""
    alg = run.method.make(run.env, run.policy, run.config)

    def step(state, seed_key, iteration, hp):
        k_eval, k_update = iteration_keys(seed_key, iteration)
        models = hp.env if run.eval_randomized else nominal(hp.env)
        eval_return, _ = evaluate(run.env, run.policy, state.theta, k_eval,
                                  flown_params(state, models), n=run.eval_rollouts,
                                  T=run.eval_steps)
        new_state, metrics = alg.update(state, k_update, hp)
        if not isinstance(metrics, Metrics):
            raise TypeError(f"method {run.method.name!r}: update must return (state, "
                            f"mcem_jax.core.base.Metrics), got {type(metrics).__name__}")
        return new_state, dict(metrics.as_dict(), eval_return=eval_return, theta=state.theta)

    return alg, step


def _iterations(step, K: int):
    """``f(state, seed_key, it0, k, hp) -> (state, metrics)``: iterations ``it0 .. it0 + k - 1``
    of ``step`` in one ``lax.fori_loop`` (``k <= K`` traced, so one program serves every
    chunk), each iteration's metrics at its index of a ``(K, ...)`` buffer. ``step`` is traced
    once (its jaxpr gives the buffer's shapes and is the loop's body)."""
    def steps(state, seed_key, it0, k, hp):
        closed, shapes = jax.make_jaxpr(step, return_shape=True)(state, seed_key, it0, hp)
        body_fn = jax_core.jaxpr_as_fun(closed)
        out_tree = jax.tree.structure(shapes)
        buf = jax.tree.map(lambda a: jnp.zeros((K,) + a.shape, a.dtype), shapes[1])

        def body(j, carry):
            state, buf = carry
            new_state, metrics = jax.tree.unflatten(
                out_tree, body_fn(*jax.tree.leaves((state, seed_key, it0 + j, hp))))
            return new_state, jax.tree.map(lambda b, x: b.at[j].set(x), buf, metrics)
        return jax.lax.fori_loop(0, k, body, (state, buf))
    return steps


def same_on_every_process(k: int) -> int:
    """Process 0's ``k`` on every process of a ``jax.distributed`` run (each times its own
    iterations, and all must run the same program with the same arguments)."""
    if jax.process_count() == 1:
        return k
    from jax.experimental import multihost_utils
    return int(multihost_utils.broadcast_one_to_all(np.int32(k)))


def seed_keys(run: Run):
    """Seed ``s``'s key is ``key(train.seed + s)``."""
    seeds = np.arange(run.seed, run.seed + run.seeds, dtype=np.uint32)
    return _seed_keys(run.prng)(seeds)


@functools.cache
def _seed_keys(name: str):
    # one small program, not the seeding rule's few operations each compiled on its own
    return jax.jit(jax.vmap(lambda s: prng.key(s, name)))


@functools.lru_cache(maxsize=None)
def _kept_where(sharding):
    """``f(mask, new, old)``: each state leaf ``old`` on the members of ``mask``, else
    ``new`` (the held members' state, :mod:`mcem_jax.training.budget`)."""
    def where(mask, new, old):
        return jax.tree.map(
            lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), o, n),
            new, old)
    return jax.jit(where, out_shardings=sharding)


class _Members(NamedTuple):
    """The (run, seed) members of a training program, placed on the devices: member ``p * S
    + s`` is run ``p``'s seed ``s``, the axis padded to a multiple of the device count."""

    keys: Any          # (M_pad,) typed keys
    hp: Any            # hyperparameters, (M_pad, ...) per leaf
    theta0: Any        # (M_pad, d)
    sharding: Any      # the member axis over a 1-D mesh of the devices
    replicated: Any    # the iteration number's
    M: int             # members before padding

    def at(self, k: int):
        """An iteration number, replicated (the compiled program's scalar argument)."""
        return jax.device_put(np.int32(k), self.replicated)


def _place(runs: list[Run], devices, label: str, sizes) -> _Members:
    """Every member's key, hyperparameters and ``theta0`` on the devices (host memory checked
    first): members are independent, so the program has no communication until the host
    reads the metrics."""
    run = runs[0]
    P, S = len(runs), run.seeds
    M = P * S
    M_pad = -(-M // len(devices)) * len(devices)
    leaves = jax.tree.leaves(run.hparams) + [run.theta0]
    resources.check_host(M_pad * (32 + sum(8 * np.size(x) for x in leaves)),
                         f"[{label}] the seeds' keys and hyperparameters", sizes)
    take = np.concatenate([np.arange(M), np.zeros(M_pad - M, np.int64)])
    key_data = np.asarray(jax.random.key_data(seed_keys(run)))          # (S, ...) uint32
    per_run = lambda xs: np.stack([np.asarray(x) for x in xs])
    host = dict(
        key=np.tile(key_data, (P,) + (1,) * (key_data.ndim - 1))[take],
        hp=jax.tree.map(lambda *x: np.repeat(per_run(x), S, axis=0)[take],
                        *[r.hparams for r in runs]),
        theta0=np.repeat(per_run([r.theta0 for r in runs]), S, axis=0)[take])
    sharding = NamedSharding(Mesh(np.asarray(devices), ("members",)), PartitionSpec("members"))
    placed = jax.tree.map(lambda x: jax.make_array_from_callback(x.shape, sharding,
                                                                 lambda i, x=x: x[i]), host)
    wrap = lambda d: jax.random.wrap_key_data(d, impl=prng.impl(run.prng))
    keys = jax.jit(jax.vmap(wrap), out_shardings=sharding)(placed["key"])
    return _Members(keys, placed["hp"], placed["theta0"], sharding,
                    NamedSharding(sharding.mesh, PartitionSpec()), M)


def _compiled(runs, alg, step, members: _Members, K: int, label: str, sizes, devices):
    """``(state0, chunk)``: the members' initial state and the one compiled program of up to
    ``K`` iterations (:func:`_iterations`), its memory checked before it runs. Every leaf of
    the state, keys, hparams and metrics has the member axis first; the iteration number is
    replicated. Fixed shardings let the (AOT) program take its own outputs back as inputs."""
    sharding, replicated = members.sharding, members.replicated
    state = resources.compile_checked(jax.jit(jax.vmap(alg.init), in_shardings=sharding,
                                              out_shardings=sharding), (members.theta0,),
                                      f"[{label}] the method's state", sizes,
                                      devices)(members.theta0)
    chunk_jit = jax.jit(jax.vmap(_iterations(step, K), in_axes=(0, 0, None, None, 0)),
                        in_shardings=(sharding, sharding, replicated, replicated, sharding),
                        out_shardings=sharding)
    args = (state, members.keys, members.at(0), members.at(0), members.hp)
    what = f"[{label}] the update"
    # a program kept by an earlier run of the same settings is loaded, not traced (cache.py)
    path = (cache.program_path(cache.program_parts(runs, K, args)) if cache.built_in(runs[0])
            else None)
    chunk = None if path is None else cache.load_program(path)
    if chunk is None:
        chunk = cache.compile_and_keep(
            path, resources.lower_checked(chunk_jit, args, what, sizes, devices))
    resources.check_memory(chunk, devices, what, sizes)
    return state, chunk


def _per_run(tree, P: int, S: int) -> list:
    """``(M_pad, ...)`` on the host -> one ``(S, ...)`` per run."""
    return [jax.tree.map(lambda x: x[p * S:(p + 1) * S], tree) for p in range(P)]


class Compiled:
    """The members' iterations flown by one compiled program of up to ``K`` iterations a
    dispatch (:func:`_compiled`), the members placed over ``devices`` (:func:`_place`)."""

    def __init__(self, runs: list[Run], K: int, label: str, devices, beat, progress: bool,
                 batched: bool):
        run = runs[0]
        self.P, self.S = len(runs), run.seeds
        alg, step = make_step(run)
        devices = list(jax.devices() if devices is None else devices)
        sizes = resources.Sizes(run.config, run.seeds, update_steps(run),
                                " or the points per piece (--chunk)" if batched else "")
        self.members = _place(runs, devices, label, sizes)
        self.K = K
        beat.phase("compiling the update")
        self.state, self.chunk = _compiled(runs, alg, step, self.members, self.K, label, sizes,
                                           devices)
        beat.note = _time_notice(run, label, self.members.keys.shape[0], devices, progress,
                                 sizes)

    def template(self):
        return fetch(self.state)

    def host_state(self):
        """The members' state on the host, without the padding (what a checkpoint keeps)."""
        return jax.tree.map(lambda x: x[:self.members.M], fetch(self.state))

    def restore(self, host) -> None:
        """A checkpoint's state, padded back to the member axis and placed as the state is."""
        M, sharding = self.members.M, self.members.sharding
        M_pad = jax.tree.leaves(self.state)[0].shape[0]

        def place(x, like):
            x = np.concatenate([x, np.repeat(x[:1], M_pad - M, 0)]) if M_pad > M else x
            return jax.make_array_from_callback(x.shape, sharding,
                                                lambda i, x=x: x[i]).astype(like.dtype)
        self.state = jax.tree.map(place, host, self.state)

    def dispatch(self, it: int, k: int, held, rows) -> list:
        """Iterations ``it .. it + k - 1`` of every member; a held member's state is put back
        (its update computed and dropped: the program is the same with and without a
        budget)."""
        m, before = self.members, self.state
        self.state, metrics = self.chunk(self.state, m.keys, m.at(it), m.at(k), m.hp)
        chunk = fetch(metrics)                                   # (M_pad, K, ...)
        pers = [_per_run(jax.tree.map(lambda x: x[:, j], chunk), self.P, self.S)
                for j in range(k)]
        if any(h.any() for h in held):
            mask = np.zeros(jax.tree.leaves(self.state)[0].shape[0], bool)
            mask[:m.M] = np.concatenate(held)
            self.state = _kept_where(m.sharding)(jax.device_put(mask, m.sharding), self.state,
                                                 before)
        return pers

    def final_returns(self, n: int, needed) -> list:
        """theta_N's evaluation, iteration N's, by the loop's own program: one update more,
        discarded and unchecked, instead of a second program compiled for it (every member
        is evaluated; ``needed`` is for flyers that can skip one)."""
        m = self.members
        last = self.chunk(self.state, m.keys, m.at(n), m.at(1), m.hp)[1]["eval_return"]
        return _per_run(fetch(last)[:, 0], self.P, self.S)

    def final(self):
        """Per run, the final thetas and observation normalisers (``None`` without one)."""
        thetas = _per_run(fetch(self.state.theta), self.P, self.S)
        norm = stacked_norm(self.state)
        return thetas, [None] * self.P if norm is None else _per_run(fetch(norm), self.P, self.S)


def _time_notice(run: Run, label: str, members: int, devices, progress: bool,
                 sizes: resources.Sizes) -> str:
    """The run-time estimate of one iteration (:func:`resources.time_notice`), when it is
    long (with ``--quiet``, when the run takes an hour or more); ``""`` for a method that does
    not declare its steps per update."""
    steps = update_steps(run)
    per_update = steps(run.config) if steps is not None else None
    if per_update is None:
        return ""
    # CPU devices share the host's cores; other devices each bring their own
    parallel = 1 if devices[0].platform == "cpu" else len(devices)
    return resources.time_notice(
        run.env, run.policy, run.theta0, jax.tree.map(jnp.asarray, run.hparams.env),
        steps=members * (per_update + run.eval_rollouts * run.eval_steps),
        batch=members * getattr(run.config, "rollouts", 1), label=f"[{label}]",
        what=f"an iteration ({members} seed(s) x {per_update:.3g} steps per update, plus "
             "evaluation)", lower=sizes,
        repeats=run.iterations, parallel=parallel, quiet=not progress,
        write=lambda line: tqdm.write(line, file=sys.stderr))


def fetch(tree):
    """Device arrays -> NumPy on this host; with several processes (``jax.distributed``) every
    process gathers the whole batch."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.device_get(tree)
