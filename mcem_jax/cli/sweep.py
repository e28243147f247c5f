"""``mcem-jax sweep``: every variant at every grid point, as the fewest compiled programs, into a
resumable store (:mod:`mcem_jax.experiments.sweep`)."""

from __future__ import annotations

import json
from pathlib import Path

from mcem_jax.cli.common import _devices, _overrides
from mcem_jax.experiments.config import ConfigError
from mcem_jax.training.files import output_folder, write_text


def cmd_sweep(args) -> int:
    from mcem_jax.experiments.sweep import export, parse_grid, run_sweep
    from mcem_jax.training import signals
    from mcem_jax.training.distributed import is_main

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

