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
``test.csv``, ``test.json`` and ``test.png`` (:mod:`mcem_jax.experiments.testset`).
``export`` writes a run's final parameters per variant and seed with the policy's description
(``controllers.json``, ``controllers.npz``) and ``mcem_controller.py``, a NumPy-only loader
(:mod:`mcem_jax.experiments.export`). ``ask`` and ``tell`` drive a learning session from outside (:mod:`mcem_jax.experiments.session`): ``ask``
writes the next plan to ``SESSION/plan.json``, ``tell`` reads a results file and saves.

Floor 5, the command line: the parser and ``main`` here, each command in the module named for
it (:mod:`.run`, :mod:`.sweep`, :mod:`.session`, :mod:`.controllers`; :mod:`.common` what they
share). Imports every floor below; nothing imports it.
"""

from __future__ import annotations

import argparse
import signal
import sys

from mcem_jax.cli.common import write_metrics  # noqa: F401  (its path before cli/ was split)
from mcem_jax.cli.controllers import cmd_export, cmd_test
from mcem_jax.cli.run import cmd_flights, cmd_landscape, cmd_run
from mcem_jax.cli.session import cmd_ask, cmd_tell
from mcem_jax.cli.sweep import cmd_sweep
from mcem_jax.experiments.config import ConfigError
from mcem_jax.experiments.store import StoreError
from mcem_jax.training.files import OutputError, forget_created, keep_created
from mcem_jax.training.flights import FlightsError
from mcem_jax.training.loop import TrainingError
from mcem_jax.training.resources import ResourceError
from mcem_jax.training.signals import Interrupted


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
    """The command line: ``argv`` (default ``sys.argv[1:]``) -> the exit code.

    Called from Python (``argv`` given: a test, a notebook), a SIGINT or SIGTERM that stopped
    the command goes on to the caller once the command has kept its work and written its one
    line: the signal is raised again under the caller's own handler (SIGINT, by default, as
    ``KeyboardInterrupt``), so a caller under ``timeout`` stops as the signal asked instead of
    seeing one command return 130 or 143 and going on."""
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
    ok, again = False, None
    try:
        from mcem_jax.training.cache import enable_caches
        from mcem_jax.training.distributed import initialize

        if getattr(args, "coordinator", None) is not None:
            if args.coordinator != "auto" and (args.num_processes is None
                                               or args.process_id is None):
                raise ConfigError("--coordinator HOST:PORT needs --num-processes and "
                                  "--process-id (or use --coordinator auto on SLURM/MPI/TPU)")
            if args.coordinator != "auto" and not 0 <= args.process_id < args.num_processes:
                raise ConfigError(f"--process-id must be in 0..{args.num_processes - 1}, "
                                  f"got {args.process_id}")
            initialize(args.coordinator, args.num_processes, args.process_id)
        enable_caches()
        code = args.func(args)
        ok = True
        return code
    except (ConfigError, TrainingError, FlightsError, OutputError, StoreError,
            ResourceError) as e:
        print(f"mcem-jax: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"mcem-jax: stopped by {e.name}: {e.detail}", file=sys.stderr)
        again = e.signum
        return e.exit_code
    except KeyboardInterrupt:          # Ctrl-C in a command that keeps nothing to resume
        print("mcem-jax: stopped by SIGINT (Ctrl-C); files are written whole, so none is "
              "half-written", file=sys.stderr)
        again = signal.SIGINT
        return 130
    finally:
        keep_created() if ok else forget_created()
        if again is not None and argv is not None:   # the caller's handler (see above)
            sys.stderr.flush()
            signal.raise_signal(again)
