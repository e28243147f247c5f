"""The pictures and printouts a user reads: labels that do not collide, titles that fit and
name the method that ran, no placeholder ticks."""

import argparse

import numpy as np
import pytest

from mcem_jax.experiments import plots


@pytest.fixture()
def kept(monkeypatch):
    """The figures the plot functions draw, kept open to be measured."""
    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    yield figs
    monkeypatch.undo()
    for f in figs:
        plots.plt.close(f)


def _overlap(labels) -> bool:
    boxes = [t.get_window_extent() for t in labels if t.get_text()]
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


def _result(steps_per_iteration: int, n: int = 41):
    it = np.arange(n)
    return {"iteration": it, "eval_return": np.tile(np.linspace(0, 60, n), (3, 1)),
            "rollouts": np.tile(it * 110, (3, 1)),
            "env_steps": np.tile(it * steps_per_iteration, (3, 1))}


@pytest.mark.parametrize("per_iteration", [1_000, 5_000, 16_000, 160_000])
def test_the_environment_steps_axis_labels_do_not_collide(tmp_path, kept, per_iteration):
    # 40 iterations of fig3_2-sized updates (its 6-digit counts collided at 5,000 a step)
    plots.learning_curves([("MCEM", _result(per_iteration)),
                           ("PoWER", _result(int(per_iteration * 0.9)))],
                          tmp_path / "c.png", title="fig 3.2")
    fig = kept[0]
    fig.canvas.draw()
    for ax in fig.axes:
        assert not _overlap(ax.get_xticklabels()), [t.get_text() for t in ax.get_xticklabels()]


def test_a_one_axis_heatmap_shows_no_placeholder_tick(tmp_path, kept):
    cells = [({"algo.gamma": g}, np.array([1.0, 2.0])) for g in (0.8, 0.9, 0.95)]
    plots.heatmap(cells, "algo.gamma", None, tmp_path / "h.png")
    fig = kept[0]
    fig.canvas.draw()
    texts = [t.get_text() for ax in fig.axes for t in ax.get_yticklabels()]
    assert "None" not in texts


def test_a_long_title_fits_a_one_flight_figure(tmp_path, kept):
    import jax

    from mcem_jax.experiments.evaluation import flight_record
    from mcem_jax.experiments.registry import get_env, get_policy

    env = get_env("helicopter")
    policy = get_policy(env)
    traj = flight_record(env, policy, np.asarray(policy.default_theta), jax.random.key(0),
                         env.default_params(), T=20)
    title = "fig 3.11: the helicopter hovering, MCEM and PoWER with four reward channels [mcem]"
    plots.flight([("start", traj)], tmp_path / "f.png", title=title)
    fig = kept[0]
    fig.canvas.draw()
    box = fig._suptitle.get_window_extent()
    width = fig.get_figwidth() * fig.dpi
    assert box.x0 >= 0 and box.x1 <= width, (box, width)


def test_the_title_names_the_method_that_ran():
    from mcem_jax.cli.common import _title
    from mcem_jax.experiments.config import load_runs

    runs = load_runs("configs/synthetic.toml", ["algo.name=\"power\""])
    args = argparse.Namespace(config="configs/synthetic.toml", set=['algo.name="power"'])
    title = _title(runs, args)
    assert "MCEM" not in title and "power" in title
    plain = argparse.Namespace(config="configs/synthetic.toml", set=None)
    assert _title(load_runs("configs/synthetic.toml"), plain).startswith("MCEM on the synthetic")


def test_metrics_extra_is_the_method_s_own_values():
    from mcem_jax.core.base import Metrics

    m = Metrics(1.0, 2, 3, 0.1, 1.0, extra={"ls_multiple": 4})
    assert m["extra"] == {"ls_multiple": 4}
    assert m["ls_multiple"] == 4 and m["sigma"] == 1.0 and m[0] == 1.0


def test_a_sweep_of_pairs_built_by_hand_prints_their_points(tmp_path):
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.experiments.sweep import export, sweep_runs

    pairs = [({"algo.sigma": s}, r) for s in (0.5, 1.0)
             for r in load_runs("configs/synthetic.toml",
                                [f"algo.sigma={s}", "train.iterations=1", "train.seeds=1"])]
    lines = []
    result = sweep_runs(pairs, out=tmp_path / "sw", progress=False, log=lines.append)
    export(result, log=lines.append)
    shown = [line for line in lines if " return " in line]
    assert len(shown) == 2
    assert "[sigma=0.5]" in shown[0] and "[sigma=1.0]" in shown[1]


def _start_result(n=6, seeds=3):
    it = np.arange(n)
    th = np.stack([np.stack([np.linspace(-2, 2, n), np.linspace(0.5, 7, n)], 1)] * seeds)
    return {"iteration": it, "eval_return": np.tile(np.linspace(0, 60, n), (seeds, 1)),
            "theta": th}


def test_the_landscape_and_curves_by_start_keep_their_legends_off_the_data(tmp_path, kept):
    """Their legends covered curves and paths; the landscape's colour bar had odd ticks (a
    linspace's levels); a band's meaning was said nowhere on the figure."""
    xs, ys = np.linspace(-3, 3, 30), np.linspace(0, 8, 30)
    V = 77.3 * np.exp(-((xs[:, None] + 1) ** 2 + (ys[None, :] - 4) ** 2) / 4)
    runs = [((-2.0, 0.5), _start_result()), ((2.0, 7.0), _start_result())]
    plots.landscape([("MCEM", xs, ys, V, runs)], tmp_path / "l.png")
    plots.curves_by_start([("MCEM", runs), ("PoWER", runs)], tmp_path / "c.png")
    for fig in kept:
        fig.canvas.draw()
        data = [ax for ax in fig.axes if ax.get_legend() is not None]
        assert data
        boxes = [ax.get_legend().get_window_extent() for ax in data]
        for ax, legend in zip(data, boxes):
            assert not legend.overlaps(ax.get_window_extent()), "the legend covers the axes"
        assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    bar = [ax for ax in kept[0].axes if ax.get_legend() is None][0]
    ticks = bar.get_yticks()
    assert len(ticks) >= 3 and np.allclose(np.diff(ticks), np.diff(ticks)[0])
    step = np.diff(ticks)[0]
    assert np.isclose(step / 10 ** np.floor(np.log10(step)), [1, 1.5, 2, 2.5, 3, 4, 5, 6, 8]).any(), ticks
    assert "sd" in kept[1].axes[0].get_legend().get_title().get_text()


def test_the_test_sets_picture_shows_its_worst_model(tmp_path, kept):
    """The colour scale was clipped at the 5th percentile, so the worst model looked like the
    next ones; it is now in the 'under' colour and ringed, with its value."""
    gx, gy = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 6))
    models = {"a": gx.ravel(), "b": gy.ravel()}
    means = np.tile(np.linspace(10, 20, 36), (2, 1))
    means[:, 7] = -5000.0                                   # one disaster
    plots.test_set([("PoWER", models, means, np.zeros(36, bool))], tmp_path / "t.png")
    fig = kept[0]
    ax = fig.axes[0]
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("worst model: -5000" in t for t in texts), texts
    sc = ax.collections[0]
    colours = sc.to_rgba(sc.get_array())
    assert np.allclose(colours[7], plots.plt.get_cmap("viridis").with_extremes(
        under="magenta").get_under())
    assert not np.allclose(colours[8], colours[7])
