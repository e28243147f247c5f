"""Live views of training: TensorBoard event files beside ``metrics.csv`` (``train.log``).

``--log tensorboard`` (or ``[train] log = "tensorboard"``) writes, with ``tensorboardX``, one
event file per variant and seed under ``OUT/tb/VARIANT/seed_S`` (a sweep: under
``OUT/tb/POINT/VARIANT/seed_S``), with the scalars of ``metrics.csv`` against the iteration:
``eval_return``, ``explore_return``, ``rollouts`` and ``env_steps`` (cumulative, as in
``metrics.csv``), ``theta/J``, and per update ``sigma``, ``step_norm`` and (line search)
``ls_multiple``. A sweep also records each point's axes as hyperparameters
(``add_hparams``: TensorBoard's HPARAMS tab), with the final return's mean and sd over seeds.
``metrics.csv`` stays the record; the event files are for watching. Open them with
``tensorboard --logdir OUT/tb``. ``train.log = "mlflow"`` or ``"wandb"`` sends the same scalars
to MLflow or Weights & Biases when that package is installed (neither is required).
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from mcem_jax.experiments.config import ConfigError
from mcem_jax.training.files import safe_name

PER_UPDATE = ("explore_return", "sigma", "step_norm", "ls_multiple", "kl_temperature", "kl")


def _needs(module: str, kind: str):
    """The tracker's package, imported, or an ImportError saying what to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"train.log = '{kind}' needs {module} (pip install {module})") from None


class Tracker:
    """What a tracker writes: ``scalar(series, tag, value, step)`` for one variant's seed (a
    ``series`` of folder-like names), ``hparams(series, values, metrics)`` and ``close()``; the
    rows of ``metrics.csv`` are turned into scalars once, here."""

    def __init__(self):
        self._used: dict[tuple, np.ndarray] = {}

    def scalar(self, series: tuple, tag: str, value: float, step: int) -> None:
        raise NotImplementedError

    def hparams(self, series: tuple, values: dict, metrics: dict) -> None:
        raise NotImplementedError

    def close(self) -> None:
        return None

    def _row(self, series, k, eval_return, rollouts, env_steps, theta, per_update=None):
        self.scalar(series, "eval_return", float(eval_return), k)
        self.scalar(series, "rollouts", int(rollouts), k)
        self.scalar(series, "env_steps", int(env_steps), k)
        for j, v in enumerate(np.ravel(theta)):
            self.scalar(series, f"theta/{j}", float(v), k)
        for name, v in (per_update or {}).items():
            self.scalar(series, name, float(v), k)

    def iteration(self, run, it: int, metrics: dict, where: tuple = ()) -> None:
        """One update's metrics of ``run`` (each ``(seeds, ...)``, as ``train``'s ``watch``
        gets them): row ``it`` of ``metrics.csv``, and the update's own values."""
        key = (*where, run.name)
        used = self._used.setdefault(key, np.zeros((run.seeds, 2), np.int64))
        for s in range(run.seeds):
            per = {name: np.asarray(metrics[name][s]) for name in PER_UPDATE
                   if name in metrics and np.size(metrics[name][s]) == 1}
            self._row((*key, f"seed_{run.seed + s}"), it, metrics["eval_return"][s],
                      used[s, 0], used[s, 1], metrics["theta"][s], per)
        used[:, 0] += np.asarray(metrics["rollouts"], np.int64).reshape(run.seeds)
        used[:, 1] += np.asarray(metrics["env_steps"], np.int64).reshape(run.seeds)

    def result(self, run, result: dict, where: tuple = (), rows=None) -> None:
        """Rows of a finished result (``rows``: which; default every row, as for a sweep
        point from the store; ``[-1]``: the last row, after a run watched live)."""
        N1 = result["eval_return"].shape[1]
        for s in range(run.seeds):
            for k in (range(N1) if rows is None else [r % N1 for r in rows]):
                per = ({"explore_return": result["explore_return"][s, k]} if k < N1 - 1
                       else {})
                self._row((*where, run.name, f"seed_{run.seed + s}"), k,
                          result["eval_return"][s, k], result["rollouts"][s, k],
                          result["env_steps"][s, k], result["theta"][s, k], per)

    def final(self, run, result: dict, where: tuple = ()) -> None:
        """The last row of ``metrics.csv`` (``theta_N`` and its evaluation)."""
        self.result(run, result, where, rows=[-1])

    def point(self, run, point: dict, result: dict, where: tuple) -> None:
        """A sweep point's axes as hyperparameters, with its final return over seeds."""
        y = np.asarray(result["eval_return"])[:, -1]
        values = {"variant": run.name,
                  **{k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                     for k, v in point.items()}}
        self.hparams((*where, run.name), values,
                     {"final_return_mean": float(y.mean()), "final_return_sd": float(y.std())})

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class TensorBoard(Tracker):
    """Event files under ``folder``: one per series (``VARIANT/seed_S``)."""

    def __init__(self, folder):
        super().__init__()
        # brax depends on tensorboardX; a stripped install may not have it
        self._Writer = _needs("tensorboardX", "tensorboard").SummaryWriter
        self.folder = Path(folder)
        self._writers: dict[tuple, object] = {}

    def writer(self, *parts: str):
        key = tuple(safe_name(p) for p in parts)
        if key not in self._writers:
            self._writers[key] = self._Writer(str(self.folder.joinpath(*key)), flush_secs=10)
        return self._writers[key]

    def scalar(self, series, tag, value, step):
        self.writer(*series).add_scalar(tag, value, step)

    def hparams(self, series, values, metrics):
        self.writer(*series).add_hparams(values, metrics, name="hparams")

    def close(self) -> None:
        for w in self._writers.values():
            w.close()
        self._writers.clear()


class MLflow(Tracker):
    """One MLflow run for the command (``mlflow`` must be installed; its tracking URI is
    MLflow's own setting, by default ``./mlruns``): metric ``SERIES.TAG`` at step ``k``, a
    sweep point's axes as parameters ``SERIES.AXIS``."""

    def __init__(self, folder):
        super().__init__()
        self.mlflow = _needs("mlflow", "mlflow")
        self.run = self.mlflow.start_run(run_name=Path(folder).name)

    def scalar(self, series, tag, value, step):
        self.mlflow.log_metric(".".join(map(safe_name, series)) + "." + tag.replace("/", "_"),
                               value, step=step)

    def hparams(self, series, values, metrics):
        prefix = ".".join(map(safe_name, series))
        self.mlflow.log_params({f"{prefix}.{k}": v for k, v in values.items()})
        for k, v in metrics.items():
            self.mlflow.log_metric(f"{prefix}.{k}", v)

    def close(self) -> None:
        if self.run is not None:
            self.mlflow.end_run()
            self.run = None


class WandB(Tracker):
    """One Weights & Biases run for the command (``wandb`` must be installed and logged in,
    or ``WANDB_MODE=offline``), files under ``folder``: metric ``SERIES/TAG`` against its own
    ``SERIES/iteration``; a sweep point's axes in the run's config under ``SERIES``."""

    def __init__(self, folder):
        super().__init__()
        self.wandb = _needs("wandb", "wandb")
        self.run = self.wandb.init(project="mcem-jax", name=Path(folder).name, dir=str(folder))
        self._defined: set = set()

    def scalar(self, series, tag, value, step):
        prefix = "/".join(map(safe_name, series))
        if prefix not in self._defined:
            self.run.define_metric(f"{prefix}/*", step_metric=f"{prefix}/iteration")
            self._defined.add(prefix)
        self.run.log({f"{prefix}/{tag}": value, f"{prefix}/iteration": step})

    def hparams(self, series, values, metrics):
        prefix = "/".join(map(safe_name, series))
        self.run.config.update({prefix: values}, allow_val_change=True)
        self.run.summary.update({f"{prefix}/{k}": v for k, v in metrics.items()})

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None


TRACKERS = {"tensorboard": lambda folder: TensorBoard(Path(folder) / "tb"),
            "mlflow": MLflow, "wandb": WandB}


def tracker(kind: str, folder) -> Tracker | None:
    """The tracker ``train.log`` names for a command writing into ``folder`` (``None`` for
    ``"none"``); a :class:`ConfigError` saying what to install for one that is not."""
    if kind == "none":
        return None
    if kind not in TRACKERS:
        raise ConfigError(f"train.log must be one of {['none', *TRACKERS]}, got {kind!r}")
    try:
        return TRACKERS[kind](folder)
    except ImportError as e:
        raise ConfigError(str(e)) from None
