"""Training: many iterations of the compiled update, over several seeds at once.

Seeds are a ``vmap`` axis of one compiled program (seed ``s`` uses
``jax.random.key(train.seed + s)``, so its numbers do not depend on how
many seeds run beside it). Each iteration first evaluates the current
deterministic policy (``eval_rollouts`` rollouts of ``eval_steps`` steps,
no exploration; mean undiscounted return), then updates it. Iterations run on the
device several per dispatch (a ``lax.fori_loop``), as many as take about a second; the
iteration's key is ``fold_in(seed_key, iteration)``, so the numbers are those of one
iteration at a time, and errors still name the iteration and seed. The final
parameters are evaluated by the same program (iteration ``N``, its update unused), so a
run compiles one program for its iterations and evaluations.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from mcem_jax import budget, cache, prng, resources, signals
from mcem_jax.base import Metrics
from mcem_jax.experiment import Run, identity
from mcem_jax.normalize import flown_params, norm_of, stacked_norm
from mcem_jax.randomize import kinds, nominal
from mcem_jax.rollout import evaluate


class TrainingError(RuntimeError):
    """The environment produced data the EM update cannot use."""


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
                            f"mcem_jax.base.Metrics), got {type(metrics).__name__}")
        return new_state, dict(metrics.as_dict(), eval_return=eval_return, theta=state.theta)

    return alg, step


# Iterations run on the device in chunks of up to MAX_ITERATIONS_PER_DISPATCH per host round
# trip, as many as take about DISPATCH_SECONDS (the first dispatch is one iteration, timed).
MAX_ITERATIONS_PER_DISPATCH = 64
DISPATCH_SECONDS = 1.0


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


def _same_on_every_process(k: int) -> int:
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


def _check(run: Run, it: int, metrics: dict):
    theta = np.asarray(metrics["theta"])
    if not np.all(np.isfinite(theta)):
        seed = run.seed + int(np.argmax(~np.all(np.isfinite(theta.reshape(len(theta), -1)), 1)))
        raise TrainingError(
            f"[{run.name}] theta became NaN or inf before iteration {it} (seed {seed}) of "
            f"method '{run.method.name}': check its hyperparameters (learning rate, clipping, "
            "exploration)")
    neg = np.asarray(metrics["negative_reward"])
    if neg.any():
        raise TrainingError(
            f"[{run.name}] environment '{run.env.name}' returned a negative reward at iteration "
            f"{it} (seed {run.seed + int(np.argmax(neg))}): the EM update reads rewards as "
            "probabilities and needs them >= 0; theta was left unchanged. Shift or transform "
            "the reward (e.g. exp(-cost)).")
    bad = np.asarray(metrics["nonfinite_rollouts"])
    m = getattr(run.config, "rollouts", None)
    if run.on_nonfinite == "drop" and m is not None and np.any(bad >= m):
        raise TrainingError(
            f"[{run.name}] every one of the {m} rollouts of iteration {it} (seed "
            f"{run.seed + int(np.argmax(bad >= m))}) had a NaN or inf, so none was left to "
            f"learn from (train.on_nonfinite = \"drop\"); environment '{run.env.name}' "
            "produces non-finite values from these parameters")
    if bad.any() and run.on_nonfinite == "error":
        raise TrainingError(
            f"[{run.name}] environment '{run.env.name}' produced a NaN or inf in {int(bad.max())} "
            f"rollout(s) at iteration {it} (seed {run.seed + int(np.argmax(bad))}); those rollouts "
            "were dropped and theta stayed finite. Set train.on_nonfinite = \"drop\" to go on "
            "dropping them.")


STATIC_FIELDS = ("config", "iterations", "seeds", "seed", "eval_rollouts", "eval_steps",
                 "on_nonfinite", "prng", "eval_randomized", "env_steps")


@functools.lru_cache(maxsize=None)
def _kept_where(sharding):
    """``f(mask, new, old)``: each state leaf ``old`` on the members of ``mask``, else
    ``new`` (the held members' state, :mod:`mcem_jax.budget`)."""
    def where(mask, new, old):
        return jax.tree.map(
            lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), o, n),
            new, old)
    return jax.jit(where, out_shardings=sharding)


def train(run: Run, progress: bool = True, devices=None, watch=None,
          checkpoint=None) -> dict[str, Any]:
    """Run ``run.iterations`` iterations for ``run.seeds`` seeds; per-iteration metrics as NumPy.

    ``watch(p, iteration, metrics)`` (optional) is called on the host as each iteration's
    metrics arrive (``p``: the run's index, 0 here; ``metrics``: one update's values, each
    ``(seeds, ...)``, with ``eval_return`` and ``theta`` of ``theta_k``), e.g. a
    :class:`mcem_jax.tracking.TensorBoard`. Off a terminal a progress line with the time
    left is written every ``run.progress_every`` seconds.

    ``checkpoint`` (a :class:`mcem_jax.checkpoint.Checkpoints`): training resumes from its
    latest checkpoint of this run, saves one every ``checkpoint.every`` seconds, and on
    SIGINT/SIGTERM (inside :func:`mcem_jax.signals.handled`) saves one and raises
    :class:`mcem_jax.signals.Interrupted`.

    Arrays are ``(seeds, iterations + 1, ...)``: entry ``k`` describes ``theta_k``
    and the rollouts and environment steps used to reach it (evaluation
    rollouts are measurement, not learning, and are not counted). Per-update
    values are ``(seeds, iterations)``: ``sigma`` (mean exploration std) and,
    with line search, ``ls_multiple`` (the multiple of the EM step taken).
    """
    return _train([run], progress, batched=False, devices=devices, watch=watch,
                  checkpoint=checkpoint)[0]


def train_batch(runs: list[Run], progress: bool = True, devices=None,
                pad_to: int | None = None, watch=None, checkpoint=None) -> list[dict[str, Any]]:
    """Train several runs that differ only in traced values (hyperparameters, environment
    parameters, ``theta0``) as one compiled program: a ``vmap`` over the runs of the ``vmap``
    over seeds. Returns one result per run, as :func:`train` would (equal to float rounding).

    ``devices`` (default ``jax.devices()``) are the devices the (run, seed) pairs are sharded
    over. ``pad_to`` pads the batch with copies of the last run (trained, then dropped) so that
    pieces of a sweep of one size reuse one compiled program.

    Raises ``ValueError`` when the runs differ in anything static (environment, policy,
    ``EMConfig``, iterations, seeds, evaluation sizes).
    """
    if not runs:
        raise ValueError("train_batch needs at least one run")
    first = static_settings(runs[0])
    for r in runs[1:]:
        mine = static_settings(r)
        diff = [f for f in first if mine[f] != first[f]]
        if diff:
            raise ValueError(f"runs '{runs[0].name}' and '{r.name}' differ in static settings "
                             f"{diff}: they cannot share one compiled program")
    n = len(runs)
    shown = None if watch is None else (lambda p, it, m: watch(p, it, m) if p < n else None)
    return _train(padded(runs, pad_to), progress, batched=True, devices=devices, watch=shown,
                  checkpoint=checkpoint)[:n]


def padded(runs: list[Run], pad_to: int | None) -> list[Run]:
    """``runs`` with copies of the last up to ``pad_to`` (what :func:`train_batch` trains)."""
    return runs + [runs[-1]] * max(0, (pad_to or 0) - len(runs))


def static_settings(run: Run) -> dict[str, Any]:
    """What must agree for runs to share one compiled program (see :func:`train_batch`)."""
    return {"env.name": run.env.name, "policy": (run.policy.name, run.policy.n_params),
            "method": run.method.name, "env.randomize": kinds(run.hparams.env),
            **{f: getattr(run, f) for f in STATIC_FIELDS}}


def static_key(run: Run):
    """:func:`static_settings` as a hashable key (runs with equal keys batch together)."""
    return tuple(static_settings(run).items())


def group_runs(runs: list[Run]) -> list[list[int]]:
    """Indices of ``runs`` grouped by static settings: one group per compiled program."""
    groups: dict[Any, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault(static_key(r), []).append(i)
    return list(groups.values())


def train_grouped(runs: list[Run], progress: bool = True,
                  devices=None) -> tuple[list[dict[str, Any]], int]:
    """Train ``runs`` as the fewest compiled programs: one :func:`train_batch` per group of
    :func:`group_runs`. Returns the results in ``runs``' order and the number of programs."""
    groups = group_runs(runs)
    results: list[Any] = [None] * len(runs)
    for idx in groups:
        for i, res in zip(idx, train_batch([runs[i] for i in idx], progress, devices)):
            results[i] = res
    return results, len(groups)


def checkpoint_name(runs: list[Run]) -> str:
    """The name training of ``runs`` checkpoints under: the run's, or a piece's fingerprint."""
    from mcem_jax.checkpoint import fingerprint

    return runs[0].name if len(runs) == 1 else f"piece-{fingerprint(runs)[:16]}"


def _restore(checkpoint, runs, state, M: int, sharding):
    """``(iteration, state, rows)`` from ``checkpoint`` (the state padded back to the member
    axis and placed as ``state`` is), or ``(0, state, [])``."""
    if checkpoint is None:
        return 0, state, []
    got = checkpoint.load(checkpoint_name(runs), runs, fetch(state))
    if got is None:
        return 0, state, []
    it, host, rows = got
    M_pad = jax.tree.leaves(state)[0].shape[0]

    def place(x, like):
        x = np.concatenate([x, np.repeat(x[:1], M_pad - M, 0)]) if M_pad > M else x
        return jax.make_array_from_callback(x.shape, sharding,
                                            lambda i, x=x: x[i]).astype(like.dtype)
    return it, jax.tree.map(place, host, state), rows


def _replay(watch, rows) -> None:
    """A resumed run's checkpointed iterations, shown to ``watch`` again (a tracker counts
    rollouts from the first iteration)."""
    if watch is not None:
        for i, per in enumerate(rows):
            for p, metrics in enumerate(per):
                watch(p, i, metrics)


def _saving(checkpoint) -> bool:
    """A checkpoint is due, or a signal asked to stop (saved first, then raised)."""
    return checkpoint is not None and (checkpoint.due() or signals.requested() is not None)


def _save(checkpoint, runs, it: int, state, rows, M: int) -> None:
    if checkpoint is not None and it > 0:
        host = jax.tree.map(lambda x: x[:M], fetch(state))
        checkpoint.save(checkpoint_name(runs), runs, it, host, rows)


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
    path = cache.program_path(program_parts(runs, K, args)) if built_in(runs[0]) else None
    chunk = None if path is None else cache.load_program(path)
    if chunk is None:
        chunk = cache.compile_and_keep(
            path, resources.lower_checked(chunk_jit, args, what, sizes, devices))
    resources.check_memory(chunk, devices, what, sizes)
    return state, chunk


def built_in(run: Run) -> bool:
    """Whether every piece of ``run`` (environment, policy, method) is the engine's own, so
    that :func:`mcem_jax.cache.source_digest` covers its code (the program cache keeps only
    those programs: a user's module may change under the same name)."""
    pieces = [getattr(run.env, f.name) for f in dataclasses.fields(run.env)]
    pieces += [run.policy.apply, run.method.make, run.method.build]
    for f in pieces:
        f = getattr(f, "func", f)                        # functools.partial
        if callable(f) and not getattr(f, "__module__", "").startswith("mcem_jax"):
            return False
    return True


def program_parts(runs: list[Run], K: int, args) -> dict:
    """What decides the training loop's program beside the engine's code: the runs' static
    settings and whole resolved configs (the first run's; a batch's runs share the rest), the
    contents of files the config names, the runs' count, ``K`` and the arguments."""
    run = runs[0]
    named = sorted({v for v in jax.tree.leaves(run.resolved)         # a dict's strings too
                    if isinstance(v, str) and len(v) < 4096 and Path(v).is_file()})
    return dict(program="train", static=repr(static_key(run)), resolved=identity(run.resolved),
                files={p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in named},
                runs=len(runs), K=K, args=cache.describe_args(args))



def _train(runs: list[Run], progress: bool, batched: bool, devices=None, watch=None,
           checkpoint=None):
    """Every (run, seed) pair is one *member* of a flat batch axis, sharded over ``devices``
    (:func:`_place`); one compiled program runs chunks of iterations (:func:`_compiled`) and
    this thin host loop checks, shows and checkpoints each iteration's metrics
    (:func:`_host_loop`), then evaluates the final parameters."""
    run = runs[0]
    if run.env.external is not None:
        return _train_external(runs, progress, watch, checkpoint)
    alg, step = make_step(run)
    P = len(runs)
    devices = list(jax.devices() if devices is None else devices)
    label = run.label if not batched else f"{P} point" + ("s" if P != 1 else "")
    sizes = resources.Sizes(run.config, run.seeds, run.method.steps,
                            " or the points per piece (--chunk)" if batched else "")
    members = _place(runs, devices, label, sizes)
    t0 = time.perf_counter()
    N = run.iterations
    K = max(1, min(N, MAX_ITERATIONS_PER_DISPATCH))
    bar = tqdm(total=N, desc=label, disable=None if progress else True, leave=False)
    with resources.Heartbeat(f"[{label}]", enabled=progress,
                             write=lambda line: tqdm.write(line, file=sys.stderr)) as beat:
        beat.phase("compiling the update")
        state, chunk_fn = _compiled(runs, alg, step, members, K, label, sizes, devices)
        compile_s = time.perf_counter() - t0
        beat.note = _time_notice(run, label, members.keys.shape[0], devices, progress, sizes)
        state, rows, first_s = _host_loop(runs, chunk_fn, state, members, K, bar, beat, progress,
                                          label, watch, checkpoint)
        compile_s += first_s
        bar.close()
        # theta_N's evaluation is iteration N's, by the loop's own program: one update more,
        # discarded and unchecked, instead of a second program compiled for it
        beat.phase("evaluating the final parameters")
        last = chunk_fn(state, members.keys, members.at(len(rows)), members.at(1),
                        members.hp)[1]["eval_return"]
        last_return = _held_returns(run, rows, _per_run(fetch(last)[:, 0], P, run.seeds))
    last_theta = _per_run(fetch(state.theta), P, run.seeds)
    norm = stacked_norm(state)
    norms = [None] * P if norm is None else _per_run(fetch(norm), P, run.seeds)
    wall_s = time.perf_counter() - t0
    return [_result(r, [row[p] for row in rows], last_return[p], last_theta[p], wall_s, compile_s,
                    norms[p]) for p, r in enumerate(runs)]


def _held_returns(run: Run, rows, last: list) -> list:
    """The final returns ``last`` (per run, ``(S,)``) with each held member's
    (:func:`mcem_jax.budget.held_return`)."""
    if run.env_steps <= 0:
        return last
    last = [np.array(x) for x in last]
    for p, x in enumerate(last):
        for s in range(len(x)):
            got = budget.held_return(rows, p, s, run.env_steps)
            x[s] = x[s] if got is None else got
    return last


def _per_run(tree, P: int, S: int) -> list:
    """``(M_pad, ...)`` on the host -> one ``(S, ...)`` per run."""
    return [jax.tree.map(lambda x: x[p * S:(p + 1) * S], tree) for p in range(P)]


def _host_loop(runs, chunk_fn, state, members: _Members, K: int, bar, beat, progress: bool,
               label: str, watch, checkpoint):
    """Chunks of iterations until ``run.iterations``, resumed from ``checkpoint``: each
    iteration's metrics checked (:func:`_check`), shown to ``watch`` and the progress bar or
    lines, a checkpoint saved when due, a signal obeyed. The first chunk is one iteration,
    timed; then as many per dispatch as fit in ``DISPATCH_SECONDS``. Returns ``(state, rows,
    seconds of the first iteration)``."""
    run = runs[0]
    P, N, M = len(runs), run.iterations, members.M
    lines = resources.ProgressLines(f"[{label}]", N, run.progress_every,
                                    enabled=progress and bar.disable,
                                    write=lambda line: tqdm.write(line, file=sys.stderr))
    it, state, rows = _restore(checkpoint, runs, state, M, members.sharding)
    if it:
        bar.update(it)
        beat.note = ""
        _replay(watch, rows)
    first_s, k = 0.0, 1
    most = run.method.steps(run.config) if run.method.steps is not None else None
    while it < N and not budget.all_spent(run.env_steps, rows, P, run.seeds):
        k = budget.dispatch(run.env_steps, most, rows, P, run.seeds, min(k, N - it))
        held = budget.spent(run.env_steps, rows, P, run.seeds)
        before = state
        t_it = time.perf_counter()
        beat.phase(f"iteration {it + 1} of {N} running" if k == 1 else
                   f"iterations {it + 1}-{it + k} of {N} running")
        state, metrics = chunk_fn(state, members.keys, members.at(it), members.at(k), members.hp)
        chunk = fetch(metrics)                                   # (M_pad, K, ...)
        elapsed = time.perf_counter() - t_it
        if it == 0:
            first_s = elapsed
        pers = [_per_run(jax.tree.map(lambda x: x[:, j], chunk), P, run.seeds)
                for j in range(k)]
        if any(h.any() for h in held):       # members that had spent the budget hold
            budget.hold(pers, rows, held, run.env_steps)
            mask = np.zeros(jax.tree.leaves(state)[0].shape[0], bool)
            mask[:M] = np.concatenate(held)
            state = _kept_where(members.sharding)(
                jax.device_put(mask, members.sharding), state, before)
        for j, per in enumerate(pers):
            for p, (r, m) in enumerate(zip(runs, per)):
                _check(r, it + j, m)
                if watch is not None:
                    watch(p, it + j, m)
            rows.append(per)
        it += k
        bar.update(k)
        shown = float(np.mean(rows[-1][0]['eval_return']))
        bar.set_postfix(eval_return=f"{shown:.3g}")
        lines.update(it, shown)
        if _saving(checkpoint):
            _save(checkpoint, runs, it, state, rows, M)
        signals.check()
        # as many iterations per dispatch as fit in DISPATCH_SECONDS (the bar moves);
        # every process dispatches process 0's choice
        k = _same_on_every_process(int(max(1, min(K, DISPATCH_SECONDS * k
                                                  / max(elapsed, 1e-9)))))
    return state, rows, first_s


def _train_external(runs: list[Run], progress: bool, watch=None, checkpoint=None):
    """Training on an environment flown outside JAX (``Env.external``): every (run, seed)
    member through :func:`mcem_jax.driver.iterate` (the method's compiled ``ask``/``tell``
    and line search), its rollouts and evaluations flown on the host. The keys are those of
    the compiled loop (:func:`iteration_keys`)."""
    from mcem_jax.driver import ExternalFlyer, iterate

    run = runs[0]
    alg = run.method.make(run.env, run.policy, run.config)
    if alg.ask is None:
        raise TrainingError(f"[{run.name}] environment '{run.env.name}' runs outside JAX, which "
                            f"needs a method with ask/tell; '{run.method.name}' "
                            "has none")
    jitted = lambda f: None if f is None else jax.jit(f)
    alg = alg._replace(ask=jitted(alg.ask), tell=jitted(alg.tell),
                       ask_line=jitted(alg.ask_line), tell_line=jitted(alg.tell_line))
    flyer = ExternalFlyer(run.env, run.policy)
    t0 = time.perf_counter()
    members = []
    for r in runs:
        keys = seed_keys(r)
        hp = jax.tree.map(jnp.asarray, r.hparams)
        members.append([(keys[s], hp, alg.init(jnp.asarray(r.theta0, jnp.result_type(float))))
                        for s in range(r.seeds)])
    rows, compile_s = [], 0.0
    # every member's state stacked on one axis, as the compiled loop checkpoints it
    all_states = lambda: jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]),
                                      *[st for mine in members for _, _, st in mine])
    it0 = 0
    if checkpoint is not None:
        got = checkpoint.load(checkpoint_name(runs), runs, all_states())
        if got is not None:
            it0, host, rows = got
            flat = [jax.tree.map(lambda x, i=i: jnp.asarray(x[i]), host)
                    for i in range(sum(len(m) for m in members))]
            members = [[(key, hp, flat.pop(0)) for key, hp, _ in mine] for mine in members]
            _replay(watch, rows)
    evaluated = lambda r, key, hp, state: flyer.evaluate(state.theta, r.eval_rollouts,
                                                         r.eval_steps, key, hp,
                                                         norm_of(state))[0]
    bar = tqdm(range(it0, run.iterations), desc=run.label, disable=None if progress else True,
               leave=False)
    lines = resources.ProgressLines(f"[{run.label}]", run.iterations, run.progress_every,
                                    enabled=progress and bar.disable,
                                    write=lambda line: tqdm.write(line, file=sys.stderr))
    for it in bar:
        if budget.all_spent(run.env_steps, rows, len(runs), run.seeds):
            break
        t_it = time.perf_counter()
        per = []
        held = budget.spent(run.env_steps, rows, len(runs), run.seeds)
        for p, r in enumerate(runs):
            out = []
            for s, (key, hp, state) in enumerate(members[p]):
                k_eval, k_update = iteration_keys(key, it)
                if held[p][s]:               # spent the budget: no update (mcem_jax.budget)
                    got = budget.held_row(rows, p, s, run.env_steps)
                    out.append(got or budget.held(dict(
                        budget.member(rows[-1][p], s), theta=np.asarray(state.theta),
                        eval_return=np.float32(evaluated(r, k_eval, hp, state)))))
                    continue
                eval_return = evaluated(r, k_eval, hp, state)
                told, m = iterate(alg, state, k_update, hp, flyer)
                out.append(dict(jax.device_get(m), eval_return=np.float32(eval_return),
                                theta=np.asarray(state.theta)))
                members[p][s] = (key, hp, told)
            stacked = {k: np.stack([np.asarray(o[k]) for o in out]) for k in out[0]}
            _check(r, it, stacked)
            if watch is not None:
                watch(p, it, stacked)
            per.append(stacked)
        rows.append(per)
        if it == 0:
            compile_s = time.perf_counter() - t_it
        shown = float(np.mean(per[0]['eval_return']))
        bar.set_postfix(eval_return=f"{shown:.3g}")
        lines.update(it + 1, shown)
        if _saving(checkpoint):
            checkpoint.save(checkpoint_name(runs), runs, it + 1, all_states(), rows)
        signals.check()
    results = []
    for p, r in enumerate(runs):
        # a held member is not evaluated again (mcem_jax.budget.held_return)
        got = [budget.held_return(rows, p, s, r.env_steps) for s in range(r.seeds)]
        last = np.array([evaluated(r, iteration_keys(key, len(rows))[0], hp, st)
                         if g is None else g
                         for g, (key, hp, st) in zip(got, members[p])], np.float32)
        theta = np.stack([np.asarray(st.theta) for _, _, st in members[p]])
        norm = stacked_norm(jax.tree.map(lambda *x: jnp.stack(x),
                                         *[st for _, _, st in members[p]]))
        results.append((r, last, theta, None if norm is None else fetch(norm)))
    wall_s = time.perf_counter() - t0
    return [_result(r, [row[p] for row in rows], last, theta, wall_s, compile_s, norm)
            for p, (r, last, theta, norm) in enumerate(results)]


def _time_notice(run: Run, label: str, members: int, devices, progress: bool,
                 sizes: resources.Sizes) -> str:
    """The run-time estimate of one iteration (:func:`resources.time_notice`), when it is
    long (with ``--quiet``, when the run takes an hour or more); ``""`` for a method that does
    not declare its steps per update."""
    per_update = run.method.steps(run.config) if run.method.steps is not None else None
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


def _result(run: Run, rows, last_return, last_theta, wall_s, compile_s, norm=None):
    """One run's result arrays; ``norm``: the final observation normaliser per seed,
    ``(shift (S, n), scale (S, n))``, saved as ``obs_shift`` / ``obs_scale``
    (``algo.normalize_obs``; the learned controller is theta with it)."""
    S, N = run.seeds, len(rows)            # fewer than run.iterations when the budget stopped it
    def stack(name, last):
        if not rows:
            return last[:, None]
        return np.concatenate([np.stack([r[name] for r in rows], 1), last[:, None]], 1)
    zeros = np.zeros((S,), np.int64)
    used = lambda name: np.concatenate(
        [zeros[:, None], np.cumsum(np.stack([r[name] for r in rows], 1).astype(np.int64), 1)], 1
    ) if rows else zeros[:, None]
    per_iteration = {name: np.stack([r[name] for r in rows], 1)
                     for name in ("ls_multiple", "sigma", "step_norm") if rows and name in rows[0]}
    if norm is not None:
        per_iteration.update(obs_shift=np.asarray(norm[0]), obs_scale=np.asarray(norm[1]))
    return dict(
        per_iteration,
        iteration=np.arange(N + 1),
        eval_return=stack("eval_return", last_return),
        explore_return=stack("explore_return", np.full((S,), np.nan)),
        theta=stack("theta", last_theta),
        rollouts=used("rollouts"),
        env_steps=used("env_steps"),
        wall_s=wall_s,
        first_iteration_s=compile_s,
    )
