"""The command line end to end: files written, errors reported without a traceback."""

import csv
import tomllib

from mcem_jax.cli import main
from mcem_jax.config import load_runs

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
    assert load_runs(table)[0].em.algo == "power"
    assert "MCEM" in capsys.readouterr().out


def test_bad_config_is_a_one_line_error(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[algo]\ngamma = 0.99\ndelta = 0.95\n")
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mcem-jax: error:") and "algo.gamma" in err and "Traceback" not in err
