"""The ``mcem-jax`` command line.

    mcem-jax run CONFIG [--set section.key=value ...] [--seeds N] [--out DIR] [--quiet]
    mcem-jax landscape CONFIG [--set ...] [--seeds N] [--out DIR] [--quiet] [--no-paths]
    mcem-jax flights CONFIG [--run DIR] [--flights F] [--steps T] [--set ...] [--out DIR]
    mcem-jax sweep CONFIG --grid section.key=v1,v2 [--grid ...] [--seeds N] [--set ...] [--out DIR]
    mcem-jax ask SESSION [--config CONFIG] [--set ...]
    mcem-jax tell SESSION RESULTS
    mcem-jax test RUN --models FILE [--episodes N] [--steps T] [--seed S] [--env NAME] [--out DIR]
    mcem-jax export RUN [--out DIR]

``run`` writes ``config.toml`` (the resolved config of every variant),
``metrics.csv`` (one row per variant, seed and iteration) and
``learning_curve.png`` into ``--out`` (default ``runs/<config name>-<time>``),
and prints a summary. ``landscape`` evaluates ``J(theta)`` on the config's
``[landscape]`` grid and trains every variant from each of its starts: it writes
``landscape.png`` (contours and paths, a panel per variant), ``landscape.npz``
(the grids), ``curves_by_start.png``, ``metrics.csv`` and ``config.toml``.
``flights`` flies ``F`` deterministic episodes of ``T`` steps from the config's
start and, with ``--run``, from every seed's final parameters in that run's
``metrics.csv``; it prints the score (mean, sd, worst), crashes and time to
crash, and writes ``flights.json`` and ``flight.png`` (one flight of each).
``sweep`` trains every variant at every grid point as the fewest compiled
programs, storing each finished point in ``OUT/sweep.sqlite`` (default
``runs/sweep-<config>-<time>``, new for each command; rerunning the same command resumes
its folder), and exports
``points.csv`` (one row per point) and ``metrics.csv`` (every iteration).
``test`` flies every learned controller of a run on a table of held-out models and writes
``test.csv``, ``test.json`` and ``test.png`` (:mod:`mcem_jax.testset`).
``export`` writes a run's final parameters per variant and seed with the policy's description
(``controllers.json``, ``controllers.npz``) and ``mcem_controller.py``, a NumPy-only loader
(:mod:`mcem_jax.export`). ``ask`` and ``tell`` drive a learning session from outside (:mod:`mcem_jax.session`): ``ask``
writes the next plan to ``SESSION/plan.json``, ``tell`` reads a results file and saves.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
import tomli_w

from mcem_jax import normalize
from mcem_jax.randomize import nominal
from mcem_jax.config import ConfigError, load_landscape, load_runs
from mcem_jax.experiment import plain, resolved_table
from mcem_jax.files import OutputError, atomic, forget_created, keep_created, output_folder
from mcem_jax.files import printable, write_text
from mcem_jax.resources import Heartbeat, ResourceError, compile_checked, time_notice
from mcem_jax.signals import Interrupted
from mcem_jax.store import StoreError
from mcem_jax.train import TrainingError, train


def write_metrics(path: Path, results) -> None:
    """``metrics.csv`` in the one schema of :mod:`mcem_jax.records`."""
    from mcem_jax.records import header, result_rows

    with atomic(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header(results[0][1]["theta"].shape[-1]))
        for run, res in results:
            w.writerows(result_rows(run.name, run.seed, res))
    norms = normalize.table(results)       # the controllers' observation normaliser, if any
    if norms is not None:
        write_text(path.with_name(normalize.FILE), json.dumps(norms, indent=1))


def summary_line(run, res) -> str:
    y = res["eval_return"]
    return (f"{run.label:<28s} return {y[:, 0].mean():8.3f} -> {y[:, -1].mean():8.3f} "
            f"+- {y[:, -1].std():.3f} (mean +- sd over {y.shape[0]} seeds, "
            f"{int(res['iteration'][-1])} iterations, {int(res['rollouts'][:, -1].mean())} "
            f"rollouts, {int(res['env_steps'][:, -1].mean())} environment steps); "
            f"{res['wall_s']:.1f} s, first iteration (compile) {res['first_iteration_s']:.1f} s")


def _overrides(args) -> list[str]:
    overrides = list(args.set or [])
    if args.seeds is not None:
        overrides.append(f"train.seeds={args.seeds}")
    if getattr(args, "log", None) is not None:
        overrides.append(f'train.log="{args.log}"')
    return overrides


def _out_dir(args, kind: str = "") -> Path:
    """The command's output folder: never an existing non-empty one unless --overwrite; a
    default name unique even for two runs started in the same second."""
    stem = Path(args.config).stem + kind
    return output_folder(args.out, str(Path("runs") / stem), overwrite=args.overwrite)


def _write_config(out: Path, runs, extra: dict | None = None) -> None:
    table = _config_table(runs)
    if extra:
        table.update(plain(extra))
    write_text(out / "config.toml", tomli_w.dumps(table))


def _title(runs, args) -> str:
    """A plot's title: the config's, and the methods that ran; after ``--set algo.name=`` the
    config's name instead of its title (one written for MCEM said MCEM above PoWER's curve)."""
    title = runs[0].resolved.get("title") or Path(args.config).stem
    if any(s.split("=", 1)[0].strip() == "algo.name" for s in (getattr(args, "set", None) or [])):
        title = Path(args.config).stem       # the config's title was written for its method
    methods = ", ".join(dict.fromkeys(r.method.name for r in runs))
    return printable(f"{title} [{methods}]")


def _jax_environments_only(runs, command: str) -> None:
    for r in runs:
        if r.env.external is not None:
            raise ConfigError(f"[{r.name}] mcem-jax {command} needs a JAX environment; "
                              f"'{r.env.name}' runs outside JAX (use run or sweep)")


def _raw_observations_only(runs, command: str, instead: str) -> None:
    """``landscape`` and ``flights`` fly bare parameters: a normalising config is refused."""
    for r in runs:
        if normalize.normalizes(r):
            raise ConfigError(f"[{r.name}] mcem-jax {command} flies parameters without an "
                              f"observation normaliser, and algo.normalize_obs is on: {instead}")


def _config_table(runs) -> dict:
    return {"variants": {r.name: {"label": r.label, **resolved_table(r)} for r in runs}}


def first_difference(a, b, where: str = "") -> str | None:
    """The first dotted key at which two config tables differ (``None``: they agree)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{where}{key}"
            got = first_difference(a[key], b[key], f"{where}{key}.")
            if got is not None:
                return got
        return None
    return None if a == b else where.rstrip(".")


def _run_folder(args, runs) -> tuple[Path, bool]:
    """``(folder, resuming)``: rerunning the same command with the same ``--out`` resumes it
    from its checkpoints (from zero if it was killed before the first); another config there
    is refused naming the first key that differs."""
    import shutil
    import tomllib

    from mcem_jax.experiment import identity

    if args.out is None or args.overwrite:
        out = _out_dir(args)
        if args.overwrite and (out / "checkpoints").is_dir():
            shutil.rmtree(out / "checkpoints")         # --overwrite trains from zero
        return out, False
    folder = Path(args.out)
    if not (folder / "config.toml").is_file():
        return _out_dir(args), False                   # a fresh folder, or not a run's
    try:
        saved = tomllib.loads((folder / "config.toml").read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise OutputError(f"--out {folder}: its config.toml cannot be read ({e}); name another "
                          "folder, or pass --overwrite") from None
    # a landscape's folder has a [landscape] table beside its variants: not this run's
    strip = lambda t: {**{k: v for k, v in plain(t).items() if k != "variants"},
                       "variants": {n: identity(v)
                                    for n, v in plain(t).get("variants", {}).items()}}
    diff = first_difference(strip(saved), strip(_config_table(runs)))
    if diff is not None:
        raise OutputError(f"--out {folder} holds a run of another config (first difference: "
                          f"{diff}): name another folder, or pass --overwrite to train this one "
                          "from zero")
    output_folder(args.out, "", resume=True)           # cleans a killed write's files
    return folder, True


def cmd_run(args) -> int:
    from mcem_jax import signals
    from mcem_jax.checkpoint import Checkpoints
    from mcem_jax.plots import learning_curves
    from mcem_jax.tracking import tracker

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

    from mcem_jax.landscape import paths, value_grid
    from mcem_jax.plots import curves_by_start, landscape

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

    from mcem_jax.evaluation import flight_record, flights
    from mcem_jax.plots import episode_trace, flight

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
    from mcem_jax.export import thetas_of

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


def cmd_sweep(args) -> int:
    from mcem_jax import signals
    from mcem_jax.distributed import is_main
    from mcem_jax.sweep import export, parse_grid, run_sweep

    if args.out:
        out = Path(args.out)
        # a sweep resumes into its own folder (one holding its store), never into another's
        output_folder(str(out), "", overwrite=args.overwrite,
                      resume=(out / "sweep.sqlite").is_file())
    elif getattr(args, "coordinator", None) is not None:
        raise ConfigError("a multi-process sweep (--coordinator) needs --out: every process "
                          "must name the same folder")
    else:
        out = _default_sweep_folder(args)
    try:
        with signals.handled():
            result = run_sweep(args.config, parse_grid(args.grid or []), _overrides(args),
                               out=out, chunk=args.chunk, devices=_devices(args),
                               progress=not args.quiet, log=lambda line: print(line, flush=True))
    except signals.Interrupted as e:
        raise signals.Interrupted(e.signum, f"[{out}] the finished points are in sweep.sqlite, the "
                                  "piece in progress checkpointed; rerun the same command to "
                                  "resume") from None
    if not is_main():
        return 0
    written = export(result)
    print(f"wrote {out}/" + ", ".join(written))
    return 0


def _sweep_command(args) -> dict:
    """What makes two sweep commands the same: the config (its path and text), the grid and
    the overrides (``--set``, ``--seeds``, ``--log``)."""
    import hashlib

    path = Path(args.config)
    try:
        text = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        text = ""                        # load_runs reports the missing file
    return {"config": str(path.resolve()), "config_sha256": text,
            "grid": list(args.grid or []), "overrides": _overrides(args)}


def _default_sweep_folder(args) -> Path:
    """``runs/sweep-<config>-<time>``, new for each command; the newest such folder of the
    same command (:func:`_sweep_command`, in its ``sweep.json``) is resumed instead."""
    stem = Path(args.config).stem
    command = _sweep_command(args)
    for folder in sorted(Path("runs").glob(f"sweep-{stem}-*"), reverse=True):
        try:
            same = json.loads((folder / "sweep.json").read_text(encoding="utf-8")) == command
        except (OSError, ValueError):
            continue
        if same and (folder / "sweep.sqlite").is_file():
            print(f"resuming {folder} (the same command's sweep; --out names another folder)",
                  flush=True)
            return folder
    out = output_folder(None, str(Path("runs") / f"sweep-{stem}"))
    write_text(out / "sweep.json", json.dumps(command, indent=1))
    return out


def cmd_ask(args) -> int:
    from mcem_jax.session import locked, open_session

    with locked(args.session):
        session = open_session(args.session, args.config, args.set or [])
        plan = session.ask()
    if hasattr(plan, "points"):
        what = (f"line search: {plan.points.shape[0]} points, {int(plan.rollouts)} rollouts of "
                f"{int(plan.steps)} steps each")
    else:
        what = f"{plan.eps.shape[0]} rollouts of at most {int(plan.steps)} steps"
    print(f"iteration {int(plan.iteration)}: {what}; wrote {Path(args.session) / 'plan.json'}")
    return 0


def cmd_tell(args) -> int:
    from mcem_jax.session import locked, open_session, read_results

    results = read_results(args.results)
    with locked(args.session):                 # a second tell waits, then finds it told
        session = open_session(args.session)
        row = session.tell(results)
    if row.get("line_search") == "pending":
        print(f"iteration {row['iteration']}: rollouts told (explore_return "
              f"{row['explore_return']:.4g}); the line search's points are next (ask)")
        return 0
    print(f"iteration {row['iteration']} told: explore_return {row['explore_return']:.4g}, "
          f"theta {row['theta']}; saved {Path(args.session) / 'state.npz'}")
    return 0


def cmd_test(args) -> int:
    from mcem_jax import testset
    from mcem_jax.export import norms_of, read_run
    from mcem_jax.randomize import RandomizeError, read_models

    for name, value in (("--episodes", args.episodes), ("--steps", args.steps)):
        if value is not None and not 1 <= value < 2 ** 31:
            raise ConfigError(f"{name} must be in 1..{2 ** 31 - 1}, got {value}")
    if not -2 ** 63 <= args.seed < 2 ** 63:
        raise ConfigError(f"--seed must fit in 64 bits, got {args.seed}")
    learned = read_run(args.run, testset.on_env(args.env))
    _jax_environments_only([run for run, _ in learned], "test")
    norms = [norms_of(args.run, run) for run, _ in learned]
    try:                                     # every variant's table, before anything flies
        tables = [read_models(args.models, run.env, nominal(run.hparams.env))
                  for run, _ in learned]
    except RandomizeError as e:
        raise ConfigError(str(e)) from None
    stem = f"test-{Path(args.models).stem}" + (f"-{args.env.replace(':', '_')}" if args.env
                                                 else "")
    out = output_folder(args.out or str(Path(args.run) / stem), "", overwrite=args.overwrite)
    tested = []
    for (run, thetas), models, norm in zip(learned, tables, norms):
        steps = args.steps or run.eval_steps
        k = len(next(iter(models.values())))
        note = time_notice(run.env, run.policy, run.theta0, nominal(run.hparams.env),
                           steps=len(thetas) * k * args.episodes * steps,
                           batch=len(thetas) * k * args.episodes, label=f"[{run.name}]",
                           lower="--episodes or --steps",
                           what=f"flying {len(thetas)} controller(s) on {k} models")
        with Heartbeat(f"[{run.name}]", note=note) as beat:
            beat.phase(f"{len(thetas)} controller(s) x {k} models x {args.episodes} "
                       f"episode(s) of {steps} steps")
            tested.append(testset.fly_controllers(run, thetas, models, episodes=args.episodes,
                                                   steps=steps, seed=args.seed, norms=norm))
        print(testset.summary_line(tested[-1]), flush=True)
    names = testset.write(out, tested, args.models)
    print(f"wrote {out}/{', '.join(names)}")
    return 0


def cmd_export(args) -> int:
    from mcem_jax.export import export_run

    out, entries = export_run(args.run, args.out, overwrite=args.overwrite)
    variants = list(dict.fromkeys(e["variant"] for e in entries))
    no_numpy = sorted({e["policy"]["name"] for e in entries if e["policy"]["family"] is None})
    print(f"exported {len(entries)} controller(s) ({len(variants)} variant(s): "
          f"{', '.join(variants)}); wrote {out}/controllers.json, controllers.npz, "
          "mcem_controller.py")
    if no_numpy:
        print(f"note: policy {', '.join(no_numpy)} has no NumPy form (Policy.spec): its "
              "parameters are exported, mcem_controller.py cannot act with them")
    return 0


def _devices(args):
    import jax

    devices = jax.devices()
    n = getattr(args, "devices", None)
    if n is not None and not 1 <= n <= len(devices):
        raise ConfigError(f"--devices {n}: this process sees {len(devices)} device(s)")
    return devices[:n] if n else devices


def _common(p, set_example: str, seeds_help: str, out_default: str) -> None:
    """The options ``run``, ``landscape`` and ``sweep`` share."""
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help=f"override a config value, e.g. --set {set_example} (repeatable)")
    p.add_argument("--seeds", type=int, help=f"{seeds_help} (overrides train.seeds)")
    p.add_argument("--out", help=f"output folder (default {out_default}); an existing "
                   "non-empty one is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out, replacing the files this command writes")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--log", choices=("none", "tensorboard", "mlflow", "wandb"),
                   help="also write TensorBoard event files under OUT/tb/ (or log to MLflow or "
                   "Weights & Biases, if installed); overrides train.log; metrics.csv stays "
                   "the record")
    p.add_argument("--devices", type=int, help="shard seeds and points over the first N devices "
                   "(default: all of jax.devices())")


class _Parser(argparse.ArgumentParser):
    """argparse's errors as one line, like every other error of the command (exit code 2)."""

    def error(self, message):
        self.exit(2, f"mcem-jax: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mcem-jax", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train on a config, write metrics and a learning-curve plot")
    r.add_argument("config", help="a TOML config, e.g. configs/synthetic.toml")
    _common(r, "algo.gamma=0.85", "number of seeds", "runs/<config>-<time>")
    r.set_defaults(func=cmd_run)
    ls = sub.add_parser("landscape", help="J(theta) on a grid over two parameters, with learning "
                        "paths from several starts (needs a [landscape] table)")
    ls.add_argument("config", help="a TOML config with a [landscape] table, e.g. configs/fig3_10.toml")
    _common(ls, "landscape.grid=[21,21]", "seeds per start", "runs/<config>-landscape-<time>")
    ls.add_argument("--no-paths", action="store_true", help="only the grid, no training")
    ls.set_defaults(func=cmd_landscape)
    fl = sub.add_parser("flights", help="fly F deterministic episodes from the start and from a "
                        "run's learned parameters; score, crashes, a plot of one flight")
    fl.add_argument("config", help="a TOML config, e.g. configs/fig3_11.toml")
    fl.add_argument("--run", help="a `mcem-jax run` output folder: also fly its learned parameters")
    fl.add_argument("--flights", type=int, default=100, help="flights per parameter set (100)")
    fl.add_argument("--steps", type=int, default=6000, help="steps per flight (6000)")
    fl.add_argument("--seed", type=int, default=0, help="key of the flights' noise (0)")
    fl.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config value, e.g. --set env.wind_north=3 (repeatable)")
    fl.add_argument("--out", help="output folder (default runs/<config>-flights-<time>)")
    fl.add_argument("--overwrite", action="store_true",
                    help="write into a non-empty --out, replacing the files this command writes")
    fl.set_defaults(func=cmd_flights)
    ak = sub.add_parser("ask", help="a session's next plan of rollouts, as SESSION/plan.json "
                        "(the first ask with --config starts the session)")
    ak.add_argument("session", help="the session folder")
    ak.add_argument("--config", help="the TOML config that starts a new session")
    ak.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config value when starting (TOML syntax)")
    ak.set_defaults(func=cmd_ask)
    tl = sub.add_parser("tell", help="the rewards of the pending plan's rollouts (a .json or "
                        ".npz results file); updates and saves the session")
    tl.add_argument("session", help="the session folder")
    tl.add_argument("results", help="the results file")
    tl.set_defaults(func=cmd_tell)
    te = sub.add_parser("test", help="fly a finished run's learned controllers on held-out "
                        "models (a CSV or TOML table): return, crashes and the worst model per "
                        "controller, a table and a picture")
    te.add_argument("run", help="a `mcem-jax run` output folder")
    te.add_argument("--models", required=True, metavar="FILE",
                    help="the test set: a .csv (a header of parameter names, a model per row) "
                    "or a .toml ([models] lists of one length, or a [grid] of axes)")
    te.add_argument("--episodes", type=int, default=10,
                    help="deterministic episodes per controller and model (10)")
    te.add_argument("--steps", type=int, help="steps per episode (default: the run's "
                    "train.eval_steps)")
    te.add_argument("--seed", type=int, default=0, help="key of the episodes' noise, the same "
                    "for every controller and model (0)")
    te.add_argument("--env", help="fly them on this environment instead of the run's (its "
                    "other [env] values kept), e.g. --env robba_mjx for a run on robba")
    te.add_argument("--out", help="output folder (default RUN/test-<models file name>)")
    te.add_argument("--overwrite", action="store_true",
                    help="write into a non-empty --out, replacing the files this command writes")
    te.set_defaults(func=cmd_test)
    ex = sub.add_parser("export", help="a finished run's controllers (final parameters and "
                        "policy, JSON and NPZ) with a NumPy-only loader, for the robot")
    ex.add_argument("run", help="a `mcem-jax run` output folder")
    ex.add_argument("--out", help="output folder (default RUN/export)")
    ex.add_argument("--overwrite", action="store_true",
                    help="write into a non-empty --out, replacing the files this command writes")
    ex.set_defaults(func=cmd_export)
    sw = sub.add_parser("sweep", help="every variant at every grid point, as the fewest compiled "
                        "programs; resumable (SQLite store)")
    sw.add_argument("config", help="a TOML config, e.g. configs/synthetic.toml")
    sw.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="an axis, e.g. --grid algo.gamma=0.85,0.95 (repeatable; lists in [..])")
    _common(sw, "algo.sigma=0.5", "seeds per point",
            "runs/sweep-<config>-<time>; the same command resumes its folder")
    sw.add_argument("--coordinator", metavar="HOST:PORT", help="join a multi-process sweep "
                    "(jax.distributed; 'auto' on SLURM/MPI/TPU); with --num-processes, --process-id")
    sw.add_argument("--num-processes", type=int, help="processes in the multi-process sweep")
    sw.add_argument("--process-id", type=int, help="this process's index; 0 writes the results")
    sw.add_argument("--chunk", default="auto", help="points per compiled call: a program's "
                    "points run in pieces of this many (default auto: at most 2^20 concurrent "
                    "rollouts, i.e. points x seeds x rollouts); each piece is stored when done")
    sw.set_defaults(func=cmd_sweep)
    return p


class _QuietPipe:
    """stdout that goes quiet when its reader has gone (``mcem-jax sweep ... | head``): the
    command finishes its work and writes its files; only the printing stops."""

    def __init__(self, stream):
        self.stream, self.closed_reader = stream, False

    def write(self, text):
        if not self.closed_reader:
            try:
                return self.stream.write(text)
            except BrokenPipeError:
                self.closed_reader = True
        return len(text)

    def flush(self):
        if not self.closed_reader:
            try:
                self.stream.flush()
            except BrokenPipeError:
                self.closed_reader = True

    def __getattr__(self, name):
        return getattr(self.stream, name)


def main(argv=None) -> int:
    for stream in (sys.stdout, sys.stderr):
        # a path with undecodable bytes is printed escaped, not a UnicodeEncodeError
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:          # --help, or a usage error (printed as one line)
        return e.code
    if not isinstance(sys.stdout, _QuietPipe):
        sys.stdout = _QuietPipe(sys.stdout)
    ok = False
    try:
        from mcem_jax.cache import enable_compilation_cache, enable_program_cache
        from mcem_jax.distributed import initialize

        if getattr(args, "coordinator", None) is not None:
            if args.coordinator != "auto" and (args.num_processes is None
                                               or args.process_id is None):
                raise ConfigError("--coordinator HOST:PORT needs --num-processes and "
                                  "--process-id (or use --coordinator auto on SLURM/MPI/TPU)")
            if args.coordinator != "auto" and not 0 <= args.process_id < args.num_processes:
                raise ConfigError(f"--process-id must be in 0..{args.num_processes - 1}, "
                                  f"got {args.process_id}")
            initialize(args.coordinator, args.num_processes, args.process_id)
        if enable_compilation_cache() is not None:
            enable_program_cache()
        code = args.func(args)
        ok = True
        return code
    except (ConfigError, TrainingError, OutputError, StoreError, ResourceError) as e:
        print(f"mcem-jax: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"mcem-jax: stopped by {e.name}: {e.detail}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:          # Ctrl-C in a command that keeps nothing to resume
        print("mcem-jax: stopped by SIGINT (Ctrl-C); files are written whole, so none is "
              "half-written", file=sys.stderr)
        return 130
    finally:
        keep_created() if ok else forget_created()


if __name__ == "__main__":
    sys.exit(main())
