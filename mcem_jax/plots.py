"""Learning curves: mean and spread over seeds, against iterations and against rollouts."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def learning_curves(curves, path: str | Path, title: str = "", ylabel: str = "return of the deterministic policy"):
    """``curves``: ``[(label, result)]`` with ``result`` from :func:`mcem_jax.train.train`.

    Draws the mean over seeds with a band of one standard deviation, against
    iterations (left) and against rollouts used (right). Returns the path.
    """
    fig, (ax_it, ax_ro) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for label, res in curves:
        y = np.asarray(res["eval_return"], float)
        mean, std = y.mean(0), y.std(0)
        n = y.shape[0]
        for ax, x in ((ax_it, res["iteration"]), (ax_ro, np.mean(res["rollouts"], 0))):
            (line,) = ax.plot(x, mean, label=f"{label} (n={n})")
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
    ax_it.set_xlabel("iteration")
    ax_ro.set_xlabel("rollouts used")
    ax_it.set_ylabel(ylabel)
    for ax in (ax_it, ax_ro):
        ax.grid(alpha=0.3)
    ax_it.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
