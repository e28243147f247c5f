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

The loop is one host loop over dispatches (:func:`_host_loop`), whatever flies the members'
iterations: :class:`mcem_jax.training.program.Compiled` (one compiled program) or
:class:`mcem_jax.training.external.External` (rollouts flown outside JAX).
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from mcem_jax.methods.em import KL_BOUND_DEFAULT, KL_BOUND_STEP_DEFAULT
from mcem_jax.training import budget, resources, signals
from mcem_jax.training.external import External
# make_step, the keys and fetch are the compiled flyer's; imported here where callers find them
from mcem_jax.training.program import (Compiled, fetch, iteration_keys,  # noqa: F401
                                       make_step, same_on_every_process, seed_keys)
from mcem_jax.training.run import Run, TrainingError, static_key, static_settings, update_steps


# Iterations run on the device in chunks of up to MAX_ITERATIONS_PER_DISPATCH per host round
# trip, as many as take about DISPATCH_SECONDS (the first dispatch is one iteration, timed).
MAX_ITERATIONS_PER_DISPATCH = 64
DISPATCH_SECONDS = 1.0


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
            "probabilities and needs them >= 0; theta was left unchanged. Set algo.kl_bound "
            f"(documented defaults: {KL_BOUND_DEFAULT} for PoWER, {KL_BOUND_STEP_DEFAULT} for MCEM) "
            "to weigh rewards of any sign and scale by their KL-bounded temperature, or "
            "transform the reward (e.g. exp(-cost)).")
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


def train(run: Run, progress: bool = True, devices=None, watch=None,
          checkpoint=None) -> dict[str, Any]:
    """Run ``run.iterations`` iterations for ``run.seeds`` seeds; per-iteration metrics as NumPy.

    ``watch(p, iteration, metrics)`` (optional) is called on the host as each iteration's
    metrics arrive (``p``: the run's index, 0 here; ``metrics``: one update's values, each
    ``(seeds, ...)``, with ``eval_return`` and ``theta`` of ``theta_k``), e.g. a
    :class:`mcem_jax.experiments.tracking.TensorBoard`. Off a terminal a progress line with the time
    left is written every ``run.progress_every`` seconds.

    ``checkpoint`` (a :class:`mcem_jax.training.checkpoint.Checkpoints`): training resumes from its
    latest checkpoint of this run, saves one every ``checkpoint.every`` seconds, and on
    SIGINT/SIGTERM (inside :func:`mcem_jax.training.signals.handled`) saves one and raises
    :class:`mcem_jax.training.signals.Interrupted`.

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
    from mcem_jax.training.checkpoint import fingerprint

    return runs[0].name if len(runs) == 1 else f"piece-{fingerprint(runs)[:16]}"


def _replay(watch, rows) -> None:
    """A resumed run's checkpointed iterations, shown to ``watch`` again (a tracker counts
    rollouts from the first iteration)."""
    if watch is not None:
        for i, per in enumerate(rows):
            for p, metrics in enumerate(per):
                watch(p, i, metrics)


def _train(runs: list[Run], progress: bool, batched: bool, devices=None, watch=None,
           checkpoint=None):
    """Every (run, seed) pair is one *member*; its iterations are flown by one of two flyers,
    :class:`~mcem_jax.training.program.Compiled` (one compiled program for every member,
    sharded over ``devices``) or :class:`~mcem_jax.training.external.External` (rollouts
    flown outside JAX, ``Env.external``). One host loop checks,
    shows and checkpoints each iteration's metrics (:func:`_host_loop`); then the final
    parameters are evaluated."""
    run = runs[0]
    P, S = len(runs), run.seeds
    label = run.label if not batched else f"{P} point" + ("s" if P != 1 else "")
    t0 = time.perf_counter()
    bar = tqdm(total=run.iterations, desc=label, disable=None if progress else True, leave=False)
    with resources.Heartbeat(f"[{label}]", enabled=progress,
                             write=lambda line: tqdm.write(line, file=sys.stderr)) as beat:
        flyer = (External(runs) if run.env.external is not None else
                 Compiled(runs, max(1, min(run.iterations, MAX_ITERATIONS_PER_DISPATCH)), label,
                          devices, beat, progress, batched))
        setup_s = time.perf_counter() - t0
        try:
            rows, first_s = _host_loop(runs, flyer, bar, beat, progress, label, watch,
                                       checkpoint)
            bar.close()
            beat.phase("evaluating the final parameters")
            # a held member is not evaluated again (mcem_jax.training.budget.held_return)
            held = [[budget.held_return(rows, p, s, run.env_steps) for s in range(S)]
                    for p in range(P)]
            last = flyer.final_returns(len(rows), [[h is None for h in mine] for mine in held])
            last = [np.array([x if h is None else h for x, h in zip(mine, hs)],
                             np.asarray(mine).dtype) for mine, hs in zip(last, held)]
            thetas, norms = flyer.final()
        finally:
            getattr(flyer, "close", lambda: None)()
    wall_s = time.perf_counter() - t0
    return [_result(r, [row[p] for row in rows], last[p], thetas[p], wall_s, setup_s + first_s,
                    norms[p]) for p, r in enumerate(runs)]


def _host_loop(runs, flyer, bar, beat, progress: bool, label: str, watch, checkpoint):
    """Dispatches of iterations until ``run.iterations`` (or every member's budget), resumed
    from ``checkpoint``: each iteration's metrics checked (:func:`_check`), shown to ``watch``
    and the progress bar or lines, a checkpoint saved when due, a signal obeyed; members that
    spent the budget held (:mod:`mcem_jax.training.budget`). The first dispatch is one
    iteration, timed; then as many as fit in ``DISPATCH_SECONDS`` (at most ``flyer.K``).
    Returns ``(rows, seconds of the first iteration)``."""
    run = runs[0]
    P, N = len(runs), run.iterations
    lines = resources.ProgressLines(f"[{label}]", N, run.progress_every,
                                    enabled=progress and bar.disable,
                                    write=lambda line: tqdm.write(line, file=sys.stderr))
    it, rows = 0, []
    got = (None if checkpoint is None else
           checkpoint.load(checkpoint_name(runs), runs, flyer.template()))
    if got is not None:
        it, host, rows = got
        flyer.restore(host)
        when = time.strftime("%Y-%m-%d %H:%M:%S",
                             time.localtime(checkpoint.loaded.stat().st_mtime))
        tqdm.write(f"[{label}] resuming from iteration {it} of {N} (checkpoint of {when})",
                   file=sys.stderr)
        bar.update(it)
        beat.note = ""
        _replay(watch, rows)
    first_s, k = 0.0, 1
    steps = update_steps(run)
    most = steps(run.config) if steps is not None else None
    while it < N and not budget.all_spent(run.env_steps, rows, P, run.seeds):
        k = budget.dispatch(run.env_steps, most, rows, P, run.seeds, min(k, N - it))
        held = budget.spent(run.env_steps, rows, P, run.seeds)
        t_it = time.perf_counter()
        beat.phase(f"iteration {it + 1} of {N} running" if k == 1 else
                   f"iterations {it + 1}-{it + k} of {N} running")
        pers = flyer.dispatch(it, k, held, rows)                  # per iteration, per run
        elapsed = time.perf_counter() - t_it
        if it == 0:
            first_s = elapsed
        if any(h.any() for h in held):       # members that had spent the budget hold
            budget.hold(pers, rows, held, run.env_steps)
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
        stop = signals.requested()           # read once: one after this is the next dispatch's
        if checkpoint is not None and (stop is not None or checkpoint.due()):
            checkpoint.save(checkpoint_name(runs), runs, it, flyer.host_state(), rows)
        signals.check(stop)
        # as many iterations per dispatch as fit in DISPATCH_SECONDS (the bar moves);
        # every process dispatches process 0's choice
        k = same_on_every_process(int(max(1, min(flyer.K, DISPATCH_SECONDS * k
                                                  / max(elapsed, 1e-9)))))
    return rows, first_s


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
                     for name in ("ls_multiple", "sigma", "step_norm", "kl_temperature", "kl")
                     if rows and name in rows[0]}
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
