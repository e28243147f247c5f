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
