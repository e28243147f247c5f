"""The command line end to end: files written, errors reported without a traceback."""

import csv
import tomllib

import pytest

from mcem_jax.cli import main
from mcem_jax.experiments.config import load_runs

TINY = """
title = "tiny"
[env]
name = "synthetic"
[algo]
rollouts = 10
T_max = 30
[train]
iterations = 3
seeds = 2
eval_steps = 30
[variants.mcem]
label = "MCEM"
[variants.power.algo]
name = "power"
H = 30
"""


@pytest.mark.slow
def test_run_writes_config_metrics_and_plot(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--seeds", "3", "--set", "env.noise=0.01", "--out", str(out),
                 "--quiet"]) == 0
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows) == 2 * 3 * 4                      # variants x seeds x (iterations + 1)
    assert {r["variant"] for r in rows} == {"mcem", "power"}
    assert rows[-1]["rollouts"] == "30"
    assert (out / "learning_curve.png").stat().st_size > 10_000
    resolved = tomllib.loads((out / "config.toml").read_text())
    assert resolved["variants"]["power"]["env"]["noise"] == 0.01
    assert resolved["variants"]["mcem"]["train"]["seeds"] == 3
    # the resolved config of a variant is itself a loadable config
    table = dict(resolved["variants"]["power"])
    table.pop("label")
    assert load_runs(table)[0].method.name == "power"
    assert "MCEM" in capsys.readouterr().out


def test_bad_config_is_a_one_line_error(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[algo]\ngamma = 0.99\ndelta = 0.95\n")
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mcem-jax: error:") and "algo.gamma" in err and "Traceback" not in err


LANDSCAPE = """
[landscape]
x = [-6.0, 1.0]
y = [-1.0, 6.0]
grid = [5, 4]
rollouts = 2
starts = [[0.0, 0.0], [-2.0, 2.0]]
"""


@pytest.mark.slow
def test_landscape_writes_the_grid_paths_and_plots(tmp_path, capsys):
    import numpy as np

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY + LANDSCAPE)
    out = tmp_path / "out"
    assert main(["landscape", str(cfg), "--out", str(out), "--quiet"]) == 0
    grid = np.load(out / "landscape.npz")
    assert grid["J_mcem"].shape == grid["J_power"].shape == (5, 4)
    np.testing.assert_allclose(grid["x"], np.linspace(-6, 1, 5))
    assert grid["J_mcem"].max() > 0 and np.all(grid["J_mcem"] >= 0)
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows) == 2 * 2 * 2 * 4                  # variants x starts x seeds x (iterations+1)
    first = [r for r in rows if r["variant"] == "mcem/start1" and r["iteration"] == "0"]
    assert [float(first[0]["theta_0"]), float(first[0]["theta_1"])] == [-2.0, 2.0]
    for name in ("landscape.png", "curves_by_start.png"):
        assert (out / name).stat().st_size > 10_000
    resolved = tomllib.loads((out / "config.toml").read_text())
    assert resolved["landscape"]["grid"] == [5, 4]
    assert "from [-2.0, 2.0]" in capsys.readouterr().out
    # --no-paths: the grid alone
    assert main(["landscape", str(cfg), "--out", str(tmp_path / "g"), "--quiet", "--no-paths"]) == 0
    assert not (tmp_path / "g" / "metrics.csv").exists()


@pytest.mark.slow
def test_landscape_grid_agrees_with_a_direct_evaluation(tmp_path):
    import jax
    import numpy as np

    from mcem_jax.core.rollout import evaluate
    from mcem_jax.experiments.config import load_landscape
    from mcem_jax.experiments.landscape import value_grid

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY + LANDSCAPE)
    runs, spec = load_landscape(cfg)
    xs, ys, V = value_grid(runs[0], spec, jax.random.key(0), batch_size=3)
    keys = jax.random.split(jax.random.key(0), V.size)
    a, b = 3, 2
    want, _ = evaluate(runs[0].env, runs[0].policy, jax.numpy.array([xs[a], ys[b]]),
                       keys[a * V.shape[1] + b], runs[0].hparams.env, n=2, T=30)
    np.testing.assert_allclose(V[a, b], float(want), rtol=1e-5)


def test_landscape_errors_name_the_problem(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    assert main(["landscape", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "[landscape] table" in capsys.readouterr().err
    for bad, field in [("grid = [1, 4]", "landscape.grid"), ("x = [1.0, -1.0]", "landscape.x"),
                       ("starts = [[1.0]]", "landscape.starts"), ("gird = [3, 3]", "did you mean 'grid'")]:
        key = bad.split(" ")[0]
        text = "\n".join(l for l in LANDSCAPE.splitlines() if not l.startswith(key + " "))
        cfg.write_text(TINY + text + "\n" + bad + "\n")
        # `run` validates the table too, so a typo there is caught before any training
        assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("mcem-jax: error:") and field in err and "Traceback" not in err


@pytest.mark.slow
def test_flights_from_the_start_and_from_a_run(tmp_path, capsys):
    import json

    cfg = tmp_path / "heli.toml"
    cfg.write_text('[env]\nname = "helicopter_channels"\n[algo]\nrollouts = 4\nT_max = 20\n'
                   'sigma = 0.01\n[train]\niterations = 1\nseeds = 2\neval_rollouts = 2\n'
                   'eval_steps = 20\n')
    run_dir = tmp_path / "run"
    assert main(["run", str(cfg), "--out", str(run_dir), "--quiet"]) == 0
    out = tmp_path / "fl"
    assert main(["flights", str(cfg), "--run", str(run_dir), "--flights", "3", "--steps", "50",
                 "--out", str(out)]) == 0
    report = json.loads((out / "flights.json").read_text())
    assert [r["which"] for r in report] == ["start", "learned, seed 0", "learned, seed 1"]
    assert all(r["flights"] == 3 and r["crashes"] == 0 and r["mean"] < 0 for r in report)
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    last = [r for r in rows if r["iteration"] == "1" and r["seed"] == "1"][0]
    assert report[2]["theta"][0] == float(last["theta_0"])
    assert (out / "flight.png").stat().st_size > 10_000
    assert "learned, seed 1" in capsys.readouterr().out
    assert main(["flights", str(cfg), "--run", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
