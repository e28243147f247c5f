"""Live views of training: TensorBoard event files beside ``metrics.csv`` (``train.log``).

``--log tensorboard`` (or ``[train] log = "tensorboard"``) writes, with ``tensorboardX``, one
event file per variant and seed under ``OUT/tb/VARIANT/seed_S`` (a sweep: under
``OUT/tb/POINT/VARIANT/seed_S``), with the scalars of ``metrics.csv`` against the iteration:
``eval_return``, ``explore_return``, ``rollouts`` and ``env_steps`` (cumulative, as in
``metrics.csv``), ``theta/J``, and per update ``sigma``, ``step_norm`` and (line search)
``ls_multiple``. A sweep also records each point's axes as hyperparameters
(``add_hparams``: TensorBoard's HPARAMS tab), with the final return's mean and sd over seeds.
``metrics.csv`` stays the record; the event files are for watching. Open them with
``tensorboard --logdir OUT/tb``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

PER_UPDATE = ("explore_return", "sigma", "step_norm", "ls_multiple")


def _safe(name: str) -> str:
    """A folder name for a variant or a point label."""
    return re.sub(r"[^A-Za-z0-9_.=,-]+", "_", str(name)).strip("_") or "_"


class TensorBoard:
    """Event files under ``folder`` (see the module docstring)."""

    def __init__(self, folder):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:              # brax depends on it; a stripped install may not
            raise ImportError("train.log = 'tensorboard' needs tensorboardX "
                              "(pip install tensorboardX)") from None
        self._Writer = SummaryWriter
        self.folder = Path(folder)
        self._writers: dict[tuple, object] = {}
        self._used: dict[tuple, np.ndarray] = {}

    def writer(self, *parts: str):
        key = tuple(_safe(p) for p in parts)
        if key not in self._writers:
            self._writers[key] = self._Writer(str(self.folder.joinpath(*key)), flush_secs=10)
        return self._writers[key]

    def iteration(self, run, it: int, metrics: dict, where: tuple = ()) -> None:
        """One update's metrics of ``run`` (each ``(seeds, ...)``, as ``train``'s ``watch``
        gets them): row ``it`` of ``metrics.csv``, and the update's own values."""
        key = (*where, run.name)
        used = self._used.setdefault(key, np.zeros((run.seeds, 2), np.int64))
        for s in range(run.seeds):
            w = self.writer(*where, run.name, f"seed_{run.seed + s}")
            w.add_scalar("eval_return", float(metrics["eval_return"][s]), it)
            w.add_scalar("rollouts", int(used[s, 0]), it)
            w.add_scalar("env_steps", int(used[s, 1]), it)
            for j, v in enumerate(np.ravel(metrics["theta"][s])):
                w.add_scalar(f"theta/{j}", float(v), it)
            for name in PER_UPDATE:
                if name in metrics and np.size(metrics[name][s]) == 1:
                    w.add_scalar(name, float(np.asarray(metrics[name][s])), it)
        used[:, 0] += np.asarray(metrics["rollouts"], np.int64).reshape(run.seeds)
        used[:, 1] += np.asarray(metrics["env_steps"], np.int64).reshape(run.seeds)

    def final(self, run, result: dict, where: tuple = ()) -> None:
        """The last row of ``metrics.csv`` (``theta_N`` and its evaluation)."""
        N = result["eval_return"].shape[1] - 1
        for s in range(run.seeds):
            w = self.writer(*where, run.name, f"seed_{run.seed + s}")
            w.add_scalar("eval_return", float(result["eval_return"][s, N]), N)
            w.add_scalar("rollouts", int(result["rollouts"][s, N]), N)
            w.add_scalar("env_steps", int(result["env_steps"][s, N]), N)
            for j, v in enumerate(result["theta"][s, N]):
                w.add_scalar(f"theta/{j}", float(v), N)

    def result(self, run, result: dict, where: tuple = ()) -> None:
        """A whole finished result (a sweep point's, from the store): every row."""
        N = result["eval_return"].shape[1] - 1
        for s in range(run.seeds):
            w = self.writer(*where, run.name, f"seed_{run.seed + s}")
            for k in range(N + 1):
                w.add_scalar("eval_return", float(result["eval_return"][s, k]), k)
                w.add_scalar("rollouts", int(result["rollouts"][s, k]), k)
                w.add_scalar("env_steps", int(result["env_steps"][s, k]), k)
                if k < N:
                    w.add_scalar("explore_return", float(result["explore_return"][s, k]), k)
                for j, v in enumerate(result["theta"][s, k]):
                    w.add_scalar(f"theta/{j}", float(v), k)

    def point(self, run, point: dict, result: dict, where: tuple) -> None:
        """A sweep point's axes as hyperparameters, with its final return over seeds."""
        y = np.asarray(result["eval_return"])[:, -1]
        hparams = {"variant": run.name,
                   **{k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                      for k, v in point.items()}}
        self.writer(*where, run.name).add_hparams(
            hparams, {"final_return_mean": float(y.mean()), "final_return_sd": float(y.std())},
            name="hparams")

    def close(self) -> None:
        for w in self._writers.values():
            w.close()
        self._writers.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def tracker(kind: str, folder):
    """The tracker ``train.log`` names (``None`` for ``"none"``)."""
    if kind == "none":
        return None
    if kind == "tensorboard":
        return TensorBoard(Path(folder) / "tb")
    raise ValueError(f"train.log must be 'none' or 'tensorboard', got {kind!r}")
