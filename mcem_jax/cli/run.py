"""``mcem-jax run``, ``landscape`` and ``flights``: train on a config, map ``J(theta)`` with
the learning paths, fly a controller."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from mcem_jax.cli.common import (_devices, _jax_environments_only, _out_dir, _overrides,
                                 _raw_observations_only, _run_folder, _title, _write_config,
                                 summary_line, write_metrics)
from mcem_jax.core import normalize
from mcem_jax.core.randomize import nominal
from mcem_jax.experiments.config import ConfigError, load_landscape, load_runs
from mcem_jax.training.files import atomic, write_text
from mcem_jax.training.loop import train
from mcem_jax.training.resources import Heartbeat, compile_checked, time_notice


def cmd_run(args) -> int:
    from mcem_jax.experiments.plots import learning_curves
    from mcem_jax.experiments.tracking import tracker
    from mcem_jax.training import signals
    from mcem_jax.training.checkpoint import Checkpoints

    runs = load_runs(args.config, _overrides(args))
    out, resuming = _run_folder(args, runs)
    ckpt = Checkpoints(out / "checkpoints", every=runs[0].checkpoint_every)
    if not resuming:
        _write_config(out, runs)
    results = []
    tb = tracker(runs[0].log, out)
    try:
        with signals.handled():
            for run in runs:
                res = ckpt.result(run)
                if res is None:
                    watch = (None if tb is None else
                             (lambda p, it, m, run=run: tb.iteration(run, it, m)))
                    res = train(run, progress=not args.quiet, devices=_devices(args),
                                watch=watch, checkpoint=ckpt)
                    ckpt.save_result(run, res)
                    if tb is not None:
                        tb.final(run, res)
                else:
                    print(f"[{run.label}] finished before this command (kept in "
                          f"{ckpt.folder}), not trained again", file=sys.stderr, flush=True)
                results.append((run, res))
                print(summary_line(run, res), flush=True)
                # what is finished is on disk as soon as it is (a kill keeps it)
                write_metrics(out / "metrics.csv", results)
                signals.check()
    except signals.Interrupted as e:
        raise signals.Interrupted(e.signum, f"[{out}] {len(results)} of {len(runs)} variant(s) "
                                  f"finished (metrics.csv), the one in progress checkpointed; "
                                  f"rerun with --out {out} to resume") from None
    finally:
        if tb is not None:
            tb.close()
    title = _title(runs, args)
    learning_curves([(r.label, res) for r, res in results], out / "learning_curve.png", title=title)
    normalized = (", " + normalize.FILE) if any(normalize.normalizes(r) for r in runs) else ""
    print(f"wrote {out}/config.toml, metrics.csv{normalized}, learning_curve.png"
          + (", tb/ (tensorboard --logdir " + str(out / "tb") + ")" if tb is not None else ""))
    return 0


def cmd_landscape(args) -> int:
    import dataclasses as dc

    import jax

    from mcem_jax.experiments.landscape import paths, value_grid
    from mcem_jax.experiments.plots import curves_by_start, landscape

    runs, spec = load_landscape(args.config, _overrides(args))
    _jax_environments_only(runs, "landscape")
    _raw_observations_only(runs, "landscape", "set algo.normalize_obs = false")
    out = _out_dir(args, "-landscape")
    _write_config(out, runs, {"landscape": dc.asdict(spec)})
    panels, by_start, results, grids = [], [], [], {}
    for run in runs:
        t0 = time.perf_counter()
        xs, ys, V = value_grid(run, spec, jax.random.key(run.seed))
        grids[run.name] = V
        a, b = np.unravel_index(V.argmax(), V.shape)
        print(f"{run.label:<28s} J(theta) on {V.shape[0]}x{V.shape[1]} grid ({V.size * spec.rollouts} "
              f"rollouts): max {V.max():.3g} at theta[{spec.params[0]}]={xs[a]:.3g}, "
              f"theta[{spec.params[1]}]={ys[b]:.3g}; {time.perf_counter() - t0:.1f} s", flush=True)
        trained = [] if args.no_paths else paths(run, spec, progress=not args.quiet, devices=_devices(args))
        for r, res in trained:
            print(summary_line(r, res), flush=True)
        results += trained
        from_starts = [(tuple(r.theta0.tolist()), res) for r, res in trained]
        panels.append((run.label, xs, ys, V, from_starts))
        by_start.append((run.label, from_starts))
    with atomic(out / "landscape.npz", "wb") as f:
        np.savez(f, x=xs, y=ys, params=np.array(spec.params),
                 **{f"J_{name}": V for name, V in grids.items()})
    title = _title(runs, args)
    landscape(panels, out / "landscape.png", title=title, params=spec.params)
    written = ["config.toml", "landscape.npz", "landscape.png"]
    if results:
        write_metrics(out / "metrics.csv", results)
        curves_by_start(by_start, out / "curves_by_start.png", title=title)
        written += ["metrics.csv", "curves_by_start.png"]
    print(f"wrote {out}/" + ", ".join(written))
    return 0


def cmd_flights(args) -> int:
    import jax
    import jax.numpy as jnp

    from mcem_jax.experiments.evaluation import flight_record, flights
    from mcem_jax.experiments.plots import episode_trace, flight

    for name, value in (("--flights", args.flights), ("--steps", args.steps)):
        if not 1 <= value < 2 ** 31:
            raise ConfigError(f"{name} must be in 1..{2 ** 31 - 1}, got {value}")
    if not -2 ** 63 <= args.seed < 2 ** 63:
        raise ConfigError(f"--seed must fit in 64 bits, got {args.seed}")
    runs = load_runs(args.config, list(args.set or []))
    _jax_environments_only(runs, "flights")
    _raw_observations_only(runs, "flights", "`mcem-jax test RUN --models FILE` flies a "
                           "normalised run's controllers with their normalisers")
    metrics = Path(args.run) / "metrics.csv" if args.run else None
    if metrics is not None and not metrics.is_file():
        raise ConfigError(f"--run {args.run}: no metrics.csv there")
    from mcem_jax.experiments.export import thetas_of

    learned = ({run.name: np.stack(list(thetas_of(metrics, run).values())) for run in runs}
               if metrics else {})
    out = _out_dir(args, "-flights")
    report, shown = [], []
    for run in runs:
        thetas = [("start", run.theta0)]
        if metrics is not None:
            thetas += [(f"learned, seed {run.seed + s}", th)
                       for s, th in enumerate(learned[run.name])]
        env_params = jax.tree.map(jnp.asarray, nominal(run.hparams.env))
        fly = jax.jit(lambda th, k: flights(run.env, run.policy, th, k, env_params, n=args.flights,
                                            T=args.steps))
        fly = compile_checked(fly, (jnp.asarray(run.theta0), jax.random.key(args.seed)),
                              f"[{run.name}] {args.flights} flights", "--flights or --steps")
        note = time_notice(run.env, run.policy, run.theta0, env_params,
                           steps=args.flights * args.steps, batch=args.flights,
                           label=f"[{run.name}]", lower="--flights or --steps",
                           what=f"flying {args.flights} flights of {args.steps} steps",
                           repeats=len(thetas))
        for which, theta in thetas:
            with Heartbeat(f"[{run.name}]", note=note) as beat:
                beat.phase(f"flying from the {which} parameters")
                summary = fly(jnp.asarray(theta), jax.random.key(args.seed)).summary()
            report.append(dict(variant=run.name, label=run.label, which=which,
                               theta=np.asarray(theta).tolist(), **summary))
            crash = (f", mean {summary['mean_steps_to_crash']:.0f} steps to crash"
                     if summary["crashes"] else "")
            print(f"{run.label:<20s} {which:<18s} score {summary['mean']:12.2f} +- "
                  f"{summary['sd']:.2f} (worst {summary['worst']:.2f}) over {args.flights} "
                  f"flights of {args.steps} steps; {summary['crashes']} crashed{crash}", flush=True)
        # one flight each: the start (once), and the first seed's learned parameters
        picks = [t for t in thetas[:2] if not (t[0] == "start" and shown)]
        for which, theta in picks:
            traj = flight_record(run.env, run.policy, theta, jax.random.key(args.seed), env_params,
                                 T=args.steps)
            shown.append(("start" if which == "start" else f"{run.label}: {which}", traj))
    write_text(out / "flights.json", json.dumps(report, indent=1))
    plot = flight if all(r.env.name.startswith("helicopter") for r in runs) else episode_trace
    plot(shown, out / "flight.png", title=_title(runs, args))
    print(f"wrote {out}/flights.json, flight.png")
    return 0

