"""A finished run's controllers for a robot's own computer (``mcem-jax export RUN``).

From a ``mcem-jax run`` folder (its ``config.toml`` and ``metrics.csv``) this writes, for every
variant and seed, the final parameters with the policy's description:

``controllers.json``   format 1 (see :mod:`mcem_jax.experiments.numpy_controller`): per controller its
                       variant, label, seed, environment, sizes, policy family and options, the
                       environment's action mapping and ``theta``;
``controllers.npz``    the same parameters as arrays, ``VARIANT/seed_S`` (for MATLAB, Julia, C);
``mcem_controller.py`` the NumPy-only loader, ``load(folder, variant, seed).act(obs)``.

A variant trained with ``algo.normalize_obs`` has its observation normaliser (the run folder's
``normalizer.json``) in its entry, ``obs_shift`` and ``obs_scale``: the loader feeds the
policy ``(obs - obs_shift) * obs_scale``.

The parameters are those of the last iteration in ``metrics.csv`` (nine significant digits,
which is every digit of a float32).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from mcem_jax.core import normalize
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.training.files import atomic, output_folder, write_text

LOADER = Path(__file__).with_name("numpy_controller.py")


def final_thetas(metrics_csv: Path, variant: str) -> dict[int, np.ndarray]:
    """``{seed: theta}`` at the last iteration of ``variant`` in a run's ``metrics.csv``."""
    with open(metrics_csv, newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r["variant"] == variant]
    if not rows:
        raise ConfigError(f"{metrics_csv} has no rows for variant '{variant}'")
    last = max(int(r["iteration"]) for r in rows)
    rows = sorted((r for r in rows if int(r["iteration"]) == last), key=lambda r: int(r["seed"]))
    keys = sorted((k for k in rows[0] if k.startswith("theta_")), key=lambda k: int(k[6:]))
    return {int(r["seed"]): np.array([float(r[k]) for k in keys]) for r in rows}


def read_run(folder, overrides=()) -> list[tuple[object, dict[int, np.ndarray]]]:
    """``[(run, {seed: theta})]`` of every variant of a ``mcem-jax run`` folder (its config with
    ``overrides``, such as another ``env.name``), or one :class:`ConfigError` line naming the
    file that is missing or unreadable."""
    folder = Path(folder)
    config, metrics = folder / "config.toml", folder / "metrics.csv"
    for path in (config, metrics):
        if not path.is_file():
            raise ConfigError(f"{folder}: no {path.name} there (not a `mcem-jax run` folder, or "
                              "one whose run has not finished)")
    return [(run, thetas_of(metrics, run)) for run in load_runs(config, list(overrides))]


def thetas_of(metrics: Path, run) -> dict[int, np.ndarray]:
    """:func:`final_thetas` of ``run``'s variant, each of the policy's size, or one
    :class:`ConfigError` line about the file (``flights --run`` reads them so too)."""
    try:
        thetas = final_thetas(metrics, run.name)
    except ConfigError:
        raise
    except (ValueError, KeyError, TypeError, csv.Error, UnicodeDecodeError) as e:
        raise ConfigError(f"{metrics}: not a metrics.csv written by `mcem-jax run` "
                          f"({type(e).__name__}: {e})") from None
    bad = [s for s, th in thetas.items() if th.shape != (run.policy.n_params,)]
    if bad:
        raise ConfigError(f"{metrics}: seed {bad[0]}'s parameters have "
                          f"{thetas[bad[0]].size} entries, the policy of variant "
                          f"'{run.name}' has {run.policy.n_params}")
    return thetas


def norms_of(folder, run) -> dict | None:
    """``{seed: (shift, scale)}``: the observation normaliser of ``run``'s controllers in the
    run folder's ``normalizer.json`` when ``run`` was trained with ``algo.normalize_obs``
    (``None`` otherwise, whatever file lies there: a folder rerun with ``--overwrite`` may
    keep an older run's); a normalised variant whose file is missing is one
    :class:`ConfigError` line."""
    if not normalize.normalizes(run):
        return None
    path = Path(folder) / normalize.FILE
    try:
        got = normalize.read_table(path, run.name, run.env.obs_size)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if got is None:
        raise ConfigError(f"{folder}: variant '{run.name}' normalises its observations, but "
                          f"{normalize.FILE} is missing or has no entry for it")
    return got


def action_mapping(env) -> dict:
    """How the environment turns the policy's output into its action (gymnasium's spaces)."""
    ext = env.external
    kind = getattr(ext, "kind", None)
    if kind in ("threshold", "argmax"):
        return {"kind": kind}
    if kind == "box":
        return {"kind": "box", "low": np.asarray(ext.low).tolist(),
                "high": np.asarray(ext.high).tolist()}
    return {"kind": "identity"}


def describe(run, seed: int, theta: np.ndarray, norm=None) -> dict:
    """One controller's entry of ``controllers.json`` (``norm``: its observation normaliser
    ``(shift, scale)``, written as ``obs_shift`` and ``obs_scale``)."""
    spec = run.policy.describe()
    entry = {"variant": run.name, "label": run.label, "seed": int(seed), "env": run.env.name,
             "obs_size": run.env.obs_size, "action_size": run.env.action_size,
             "policy": {"name": run.policy.name, **(spec or {"family": None})},
             "action": action_mapping(run.env), "theta": [float(v) for v in theta]}
    if norm is not None:
        entry.update(obs_shift=[float(v) for v in norm[0]],
                     obs_scale=[float(v) for v in norm[1]])
    return entry


def export_run(folder, out=None, overwrite: bool = False) -> tuple[Path, list[dict]]:
    """Write a run's controllers into ``out`` (default ``FOLDER/export``); returns the folder
    and the entries written."""
    entries = []
    for run, thetas in read_run(folder):
        norms = norms_of(folder, run) or {}
        entries += [describe(run, s, th, norms.get(s)) for s, th in thetas.items()]
    out = output_folder(str(Path(folder) / "export" if out is None else out), "",
                        overwrite=overwrite)
    buf = io.BytesIO()
    np.savez(buf, **{f"{e['variant']}/seed_{e['seed']}": np.asarray(e["theta"])
                     for e in entries})
    with atomic(out / "controllers.npz", "wb") as f:
        f.write(buf.getvalue())
    write_text(out / "controllers.json",
               json.dumps({"format": 1, "run": str(Path(folder)), "controllers": entries},
                          indent=1))
    write_text(out / "mcem_controller.py", LOADER.read_text(encoding="utf-8"))
    return out, entries
