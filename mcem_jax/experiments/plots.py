"""Learning curves: mean and spread over seeds, against iterations and against rollouts."""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402


def _save(fig, path, title: str = "", tight: bool = True) -> Path:
    """Title, save (``tight``: tight_layout, else a tight bounding box for colorbars), close."""
    if title:
        # wrapped to the figure's width (a one-panel figure clipped a long config title)
        fig.suptitle(textwrap.fill(title, max(30, int(fig.get_figwidth() * 9))))
    from mcem_jax.training.files import atomic

    path = Path(path)
    if tight:
        fig.tight_layout()
    with atomic(path, "wb") as f:          # the picture appears whole or not at all
        fig.savefig(f, format=path.suffix[1:] or "png", dpi=110,
                    **({} if tight else {"bbox_inches": "tight"}))
    plt.close(fig)
    return path


def learning_curves(curves, path: str | Path, title: str = "", ylabel: str = "return of the deterministic policy"):
    """``curves``: ``[(label, result)]`` with ``result`` from :func:`mcem_jax.training.loop.train`.

    Draws the mean over seeds with a band of one standard deviation, against
    iterations, against rollouts used and against environment steps used
    (line-search rollouts included in both). Returns the path.
    """
    fig, (ax_it, ax_ro, ax_st) = plt.subplots(1, 3, figsize=(15, 4), sharey=True)
    for label, res in curves:
        y = np.asarray(res["eval_return"], float)
        mean, std = y.mean(0), y.std(0)
        n = y.shape[0]
        for ax, x in ((ax_it, res["iteration"]), (ax_ro, np.mean(res["rollouts"], 0)),
                      (ax_st, np.mean(res["env_steps"], 0))):
            (line,) = ax.plot(x, mean, label=f"{label} (n={n})")
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
    ax_it.set_xlabel("iteration")
    ax_ro.set_xlabel("rollouts used")
    ax_st.set_xlabel("environment steps used")
    for ax in (ax_ro, ax_st):
        # counts of 10^5 and more as a x10^k offset, at most 6 ticks (fig3_2's collided)
        ax.xaxis.set_major_locator(MaxNLocator(6))
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4), useMathText=True)
    ax_it.set_ylabel(ylabel)
    for ax in (ax_it, ax_ro, ax_st):
        ax.grid(alpha=0.3)
    ax_it.legend(fontsize=8, title=BAND, title_fontsize=7)
    return _save(fig, path, title)


# what a shaded band is, said on every figure that draws one
BAND = "mean over seeds; band: +-1 sd"


def _legend_below(ax, n: int, **kw):
    """The legend under the axes, outside the data (a legend inside covered curves and paths)."""
    return ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16),
                     ncol=max(1, min(2, n)), frameon=False, **kw)


def landscape(panels, path: str | Path, title: str = "", params=(0, 1)):
    """Contour of ``J(theta)`` with learning paths, one panel per variant (thesis figs 3.9-3.10).

    ``panels``: ``[(panel_title, xs, ys, V, [(start, result)])]``; every seed's
    path is drawn, the first seed's boldest, from a circle (start) to a cross (end).
    """
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n + 0.8, 4.4), squeeze=False)
    vmax = max(float(np.nanmax(p[3])) for p in panels) or 1.0
    levels = MaxNLocator(nbins=14).tick_values(0.0, vmax)      # round values, not a linspace's
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (ptitle, xs, ys, V, runs) in zip(axes[0], panels):
        cs = ax.contourf(xs, ys, np.asarray(V).T, levels=levels, cmap="viridis")
        i, j = params
        for c, (start, res) in zip(colors * 10, runs):
            th = np.asarray(res["theta"])                     # (S, N+1, d)
            for s in range(th.shape[0])[::-1]:
                ax.plot(th[s, :, i], th[s, :, j], color=c, lw=1.6 if s == 0 else 0.6,
                        alpha=1.0 if s == 0 else 0.35)
                ax.plot(th[s, -1, i], th[s, -1, j], "x", color=c, ms=5 if s == 0 else 3)
            ax.plot(th[0, 0, i], th[0, 0, j], "o", color=c, mec="white", ms=7,
                    label=f"from ({start[i]:g}, {start[j]:g})")
        ax.set_xlim(xs[0], xs[-1])
        ax.set_ylim(ys[0], ys[-1])
        ax.set_xlabel(f"theta[{i}]")
        ax.set_ylabel(f"theta[{j}]")
        ax.set_title(ptitle, fontsize=10)
        if runs:
            _legend_below(ax, len(runs))
    fig.colorbar(cs, ax=axes[0].tolist(), label="J(theta): return of the deterministic policy",
                 ticks=MaxNLocator(nbins=7))
    return _save(fig, path, title, tight=False)


def curves_by_start(panels, path: str | Path, title: str = ""):
    """Learning curves from several starts, one panel per variant: ``[(panel_title, [(start, result)])]``."""
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4), sharey=True, squeeze=False)
    for ax, (ptitle, runs) in zip(axes[0], panels):
        for start, res in runs:
            y = np.asarray(res["eval_return"], float)
            mean, std = y.mean(0), y.std(0)
            (line,) = ax.plot(res["iteration"], mean, label=f"from {list(start)} (n={y.shape[0]})")
            ax.fill_between(res["iteration"], mean - std, mean + std, color=line.get_color(),
                            alpha=0.15, lw=0)
        ax.set_title(ptitle, fontsize=10)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        _legend_below(ax, len(runs), title=BAND, title_fontsize=7)
    axes[0][0].set_ylabel("return of the deterministic policy")
    return _save(fig, path, title, tight=False)


def episode_trace(episodes, path: str | Path, title: str = ""):
    """Any environment's episodes, one column each (``[(label, Trajectory)]``): every
    observation component (top) and every action (bottom) against the step; steps after the
    episode ended are not drawn."""
    fig, axes = plt.subplots(2, len(episodes), figsize=(5.5 * len(episodes), 5.5),
                             sharex=True, squeeze=False)
    for col, (label, traj) in enumerate(episodes):
        mask = np.asarray(traj.mask, bool)
        n = int(mask.sum())
        for ax, values, name in ((axes[0][col], np.asarray(traj.obs, float), "obs"),
                                 (axes[1][col], np.asarray(traj.action, float), "action")):
            values = values.reshape(len(mask), -1)
            for k in range(values.shape[1]):
                ax.plot(np.arange(n), values[:n, k], lw=0.8, label=f"{name}[{k}]")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
            if values.shape[1] <= 12:
                ax.legend(fontsize=7, loc="upper right")
        ended = "" if n == len(mask) else f", ended at step {n}"
        axes[0][col].set_title(f"{label}{ended}", fontsize=10)
        axes[1][col].set_xlabel("step")
    return _save(fig, path, title)


def flight(flights, path: str | Path, title: str = "", dt: float = 0.1):
    """Position error and attitude over one flight each: ``[(label, Trajectory)]``.

    Uses the helicopter's observation layout (body-frame position error at
    3..5, quaternion ``x, y, z`` at 9..11); masked (post-crash) steps are not drawn.
    """
    fig, axes = plt.subplots(2, len(flights), figsize=(5.5 * len(flights), 5.5), sharex=True,
                             squeeze=False)
    for col, (label, traj) in enumerate(flights):
        obs, mask = np.asarray(traj.obs, float), np.asarray(traj.mask, bool)
        n = int(mask.sum())
        t = np.arange(n) * dt
        for ax, sl, names, unit in ((axes[0][col], slice(3, 6), "xyz", "position error (m)"),
                                    (axes[1][col], slice(9, 12), ("q_x", "q_y", "q_z"),
                                     "attitude (quaternion x, y, z)")):
            for k, name in zip(range(sl.start, sl.stop), names):
                ax.plot(t, obs[:n, k], lw=0.8, label=name)
            ax.set_ylabel(unit)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        ended = "" if n == len(mask) else f", crashed at {n * dt:.1f} s"
        axes[0][col].set_title(f"{label}{ended}", fontsize=10)
        axes[1][col].set_xlabel("time (s)")
    return _save(fig, path, title)


def heatmap(cells, x_axis: str, y_axis: str, path: str | Path, title: str = "",
            panel_axes=()):
    """Final return over two sweep axes, mean with its sd written in each cell.

    ``cells``: ``[(point, values)]``, ``point`` a dict of axis values and
    ``values`` the final returns over seeds. One panel per combination of the
    other axes (``panel_axes``).
    """
    def keyed(values):
        seen = []
        for v in values:
            if v not in seen:
                seen.append(v)
        return seen

    xs = keyed([p[x_axis] for p, _ in cells])
    ys = keyed([p[y_axis] for p, _ in cells]) if y_axis else [None]
    panels = keyed([tuple(p[a] for a in panel_axes) for p, _ in cells])
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels) + 1, 3.2 + 0.3 * len(ys)),
                             squeeze=False)
    means = [float(np.mean(v)) for _, v in cells]
    vmin, vmax = min(means), max(means)
    for n, (ax, panel) in enumerate(zip(axes[0], panels)):
        M = np.full((len(ys), len(xs)), np.nan)
        S = np.full_like(M, np.nan)
        for p, v in cells:
            if tuple(p[a] for a in panel_axes) != panel:
                continue
            i = ys.index(p[y_axis]) if y_axis else 0
            j = xs.index(p[x_axis])
            M[i, j], S[i, j] = np.mean(v), np.std(v)
        im = ax.imshow(M, cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto", origin="lower")
        for i in range(len(ys)):
            for j in range(len(xs) if M.size <= 400 else 0):     # numbers only where legible
                if np.isfinite(M[i, j]):
                    ax.text(j, i, f"{M[i, j]:.3g}\n±{S[i, j]:.2g}", ha="center", va="center",
                            fontsize=7, color="white" if M[i, j] < (vmin + vmax) / 2 else "black")
        ax.set_xticks(range(len(xs)), [str(x) for x in xs])
        if y_axis:
            ax.set_yticks(range(len(ys)), [str(y) for y in ys])
        else:
            ax.set_yticks([])                   # one axis: no y values (it showed 'None')
        ax.set_xlabel(x_axis)
        ax.set_ylabel(y_axis or "" if n == 0 else "")
        ax.set_title(", ".join(f"{a}={v}" for a, v in zip(panel_axes, panel)), fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), label="final return (mean over seeds)")
    return _save(fig, path, title, tight=False)


def sweep_curves(items, panel_axis: str | None, path: str | Path, title: str = "",
                 ylabel: str = "return of the deterministic policy"):
    """A sweep's learning curves against rollouts used: one panel per value of
    ``panel_axis``, in each one line (mean, band of one sd over seeds) per combination of the
    other axes. ``items``: ``[(point, result)]``, ``point`` a dict ``{axis: value}``."""
    values = list(dict.fromkeys(p.get(panel_axis) for p, _ in items)) if panel_axis else [None]
    fig, axes = plt.subplots(1, len(values), figsize=(4.6 * len(values), 3.8), sharey=True,
                             squeeze=False)
    colors = plt.get_cmap("tab10").colors
    for ax, v in zip(axes[0], values):
        mine = [(p, r) for p, r in items if panel_axis is None or p.get(panel_axis) == v]
        for c, (p, res) in zip(colors * 10, mine):
            y = np.asarray(res["eval_return"], float)
            x = np.mean(res["rollouts"], 0)
            mean, std = y.mean(0), y.std(0)
            label = ", ".join(f"{k.split('.')[-1]}={w}" for k, w in p.items()
                              if k != panel_axis) or "run"
            ax.plot(x, mean, color=c, label=label, lw=1.2)
            ax.fill_between(x, mean - std, mean + std, color=c, alpha=0.15, lw=0)
        ax.set_title(f"{panel_axis} = {v}" if panel_axis else "", fontsize=10)
        ax.set_xlabel("rollouts used")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, title=BAND, title_fontsize=7)
    axes[0][0].set_ylabel(ylabel)
    return _save(fig, path, title)


def test_set(panels, path: str | Path, title: str = ""):
    """Return per held-out model, a panel per variant: ``[(label, models, means, crashed)]``
    with ``models`` ``{name: (K,)}``, ``means`` ``(S, K)`` (each seed's mean per model) and
    ``crashed`` ``(K,)`` (any flight on the model ended early, drawn as a red x).

    Two varied parameters: the models over their plane, coloured by the mean over seeds (one
    colour scale for all panels). One: the mean over seeds with a band of one sd, along it.
    Otherwise: the same per model index."""
    models = panels[0][1]
    varied = [n for n, v in models.items() if np.unique(np.asarray(v)).size > 1]
    if len(varied) == 2:
        cols = min(4, len(panels))
        rows = -(-len(panels) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + 1.2, 3.8 * rows),
                                 squeeze=False, sharex=True, sharey=True)
        allm = np.concatenate([np.asarray(m).mean(axis=0) for _, _, m, _ in panels])
        # the scale from the 5th percentile up, so a few disasters do not flatten it; the
        # models below it in the 'under' colour, and each panel's worst model ringed
        vmin, vmax = np.percentile(allm, 5), allm.max()
        cmap = plt.get_cmap("viridis").with_extremes(under="magenta")
        x, y = (np.asarray(models[n], float) for n in varied)
        for ax in axes.flat[len(panels):]:
            ax.set_visible(False)
        for ax, (label, _, means, crashed) in zip(axes.flat, panels):
            mean = np.asarray(means).mean(axis=0)
            sc = ax.scatter(x, y, c=mean, vmin=vmin, vmax=vmax, cmap=cmap, s=36)
            w = int(np.argmin(mean))
            ax.scatter(x[w], y[w], s=160, facecolors="none", edgecolors="black", lw=1.5,
                       label=f"worst model: {mean[w]:.4g}")
            crashed = np.asarray(crashed, bool)
            if crashed.any():
                ax.scatter(x[crashed], y[crashed], marker="x", c="red", s=60,
                           label=f"a flight ended early ({int(crashed.sum())})")
            ax.set_title(textwrap.fill(label, 40), fontsize=10)
            ax.grid(alpha=0.3)
            _legend_below(ax, 2)
        for ax in axes[-1]:
            ax.set_xlabel(varied[0])
        for ax in axes[:, 0]:
            ax.set_ylabel(varied[1])
        fig.colorbar(sc, ax=list(axes.flat), extend="min",
                     label=f"mean return over seeds (magenta: below the 5th percentile, "
                     f"{vmin:.4g})")
        return _save(fig, path, title, tight=False)
    fig, ax = plt.subplots(figsize=(8, 4))
    if len(varied) == 1:
        xs, xlabel = np.asarray(models[varied[0]], float), varied[0]
    else:
        xs, xlabel = np.arange(len(next(iter(models.values())))), "model"
    order = np.argsort(xs, kind="stable")
    for label, _, means, crashed in panels:
        means = np.asarray(means)
        mu, sd = means.mean(axis=0)[order], means.std(axis=0)[order]
        line, = ax.plot(xs[order], mu, marker="o", ms=3, label=label)
        ax.fill_between(xs[order], mu - sd, mu + sd, color=line.get_color(), alpha=0.2)
        bad = np.asarray(crashed, bool)[order]
        ax.scatter(xs[order][bad], mu[bad], marker="x", c="red", s=50, zorder=3)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean return (band: sd over seeds; x: a flight ended early)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path, title)
