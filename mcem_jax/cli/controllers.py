"""``mcem-jax test`` and ``export``: a run's learned controllers on held-out models, and written
out for a NumPy-only loader."""

from __future__ import annotations

from pathlib import Path

from mcem_jax.cli.common import _jax_environments_only
from mcem_jax.core.randomize import nominal
from mcem_jax.experiments.config import ConfigError
from mcem_jax.training.files import output_folder
from mcem_jax.training.resources import Heartbeat, time_notice


def cmd_test(args) -> int:
    from mcem_jax.core.randomize import RandomizeError, read_models
    from mcem_jax.experiments import testset
    from mcem_jax.experiments.export import norms_of, read_run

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
    from mcem_jax.experiments.export import export_run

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

