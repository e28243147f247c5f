"""What the commands share: their output folders, the config they write beside their results,
``metrics.csv`` and the summary line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import tomli_w

from mcem_jax.core import normalize
from mcem_jax.experiments.config import ConfigError
from mcem_jax.training.files import OutputError, atomic, output_folder, printable, write_text
from mcem_jax.training.run import plain, resolved_table


def write_metrics(path: Path, results) -> None:
    """``metrics.csv`` in the one schema of :mod:`mcem_jax.experiments.records`."""
    from mcem_jax.experiments.records import header, result_rows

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

    from mcem_jax.training.run import identity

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


def _devices(args):
    import jax

    devices = jax.devices()
    n = getattr(args, "devices", None)
    if n is not None and not 1 <= n <= len(devices):
        raise ConfigError(f"--devices {n}: this process sees {len(devices)} device(s)")
    return devices[:n] if n else devices

