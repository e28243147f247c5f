"""Sweeps: grid points as the fewest programs, equal to single runs, resumable after SIGKILL."""

import csv
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mcem_jax.cli import main
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.experiments.store import Store
from mcem_jax.experiments.sweep import expand, parse_grid, points
from mcem_jax.training.loop import train

TINY = """
[env]
name = "synthetic"
[algo]
rollouts = 8
T_max = 20
H = 20
[train]
iterations = 3
seeds = 2
eval_steps = 20
"""


def test_grid_parsing_and_errors_before_any_compilation():
    grid = parse_grid(["algo.gamma=0.85, 0.95", "algo.name=mcem,power", "algo.sigma=[1.0,0.5],2.0"])
    assert grid == {"algo.gamma": [0.85, 0.95], "algo.name": ["mcem", "power"],
                    "algo.sigma": [[1.0, 0.5], 2.0]}
    assert len(points(grid)) == 8 and points(grid)[1] == {"algo.gamma": 0.85, "algo.name": "mcem",
                                                          "algo.sigma": 2.0}
    for bad, msg in [(["algo.gamma="], "no values"), (["gamma=0.9"], "section.key"),
                     (["algo.gamma"], "section.key"), (["algo.gamma=1", "algo.gamma=2"], "twice")]:
        with pytest.raises(ConfigError, match=msg):
            parse_grid(bad)
    cfg = {"env": {"name": "synthetic"}}
    with pytest.raises(ConfigError, match="algo.gamam.*did you mean 'gamma'"):
        expand(cfg, parse_grid(["algo.gamam=0.9"]))
    with pytest.raises(ConfigError, match="algo.rollouts must be an integer.*rollouts=ten"):
        expand(cfg, parse_grid(["algo.rollouts=ten"]))
    with pytest.raises(ConfigError, match="algo.gamma.*delta"):
        expand(cfg, parse_grid(["algo.gamma=0.995"]))


@pytest.mark.slow
def test_sweep_points_equal_single_runs_and_a_rerun_resumes(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "sw"
    argv = ["sweep", str(cfg), "--grid", "algo.gamma=0.85,0.95", "--grid", "env.noise=0.003,0.03",
            "--grid", "algo.name=mcem,power", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    # PoWER reads no gamma: its points at the two gammas are one run, trained once
    assert "8 points" in text and "in 2 compiled program(s)" in text and "6 to run" in text
    rows = list(csv.DictReader((out / "points.csv").open()))
    assert len(rows) == 8 and len({r["key"] for r in rows}) == 6
    power = [r for r in rows if r["algo.name"] == "power"]
    assert len({(r["env.noise"], r["key"]) for r in power}) == 2
    for name in ("heatmap.png", "curves.png"):
        assert (out / name).stat().st_size > 10_000
    # a swept point equals the same config run alone
    with Store(out / "sweep.sqlite") as store:
        by_key = {r["key"]: r for r in store.rows()}
    stored = {(float(r["algo.gamma"]), float(r["env.noise"]), r["algo.name"]): by_key[r["key"]]
              for r in rows}
    run = load_runs(cfg, ["algo.gamma=0.85", "env.noise=0.03", 'algo.name="power"'])[0]
    alone = train(run, progress=False)
    got = stored[(0.85, 0.03, "power")]["result"]
    np.testing.assert_allclose(got["eval_return"], alone["eval_return"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["theta"], alone["theta"], rtol=1e-5, atol=1e-5)
    # the same command again: nothing to run, same table
    assert main(argv) == 0
    assert "6 already in" in capsys.readouterr().out
    assert list(csv.DictReader((out / "points.csv").open())) == rows
    # a changed config is stored beside, not mixed: new keys
    assert main(argv + ["--set", "algo.rollouts=9"]) == 0
    with Store(out / "sweep.sqlite") as store:
        assert len(store.rows()) == 12


@pytest.mark.slow
def test_sweep_killed_with_sigkill_resumes_to_the_uninterrupted_result(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY.replace("iterations = 3", "iterations = 40"))
    grid = ["--grid", "algo.gamma=0.85,0.95", "--grid", "algo.name=mcem,power"]
    cmd = [sys.executable, "-m", "mcem_jax.cli", "sweep", str(cfg), *grid, "--quiet"]
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    # no compilation cache: the first program must still be compiling the second when it is killed
    proc = subprocess.Popen(cmd + ["--out", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "MCEM_JAX_CACHE_DIR": "off"})
    db = killed / "sweep.sqlite"
    deadline = time.time() + 240
    stored = 0
    while time.time() < deadline and proc.poll() is None:
        if db.exists():
            try:
                stored = sqlite3.connect(db).execute("SELECT COUNT(*) FROM points").fetchone()[0]
            except sqlite3.OperationalError:
                stored = 0
            if stored:
                break
        time.sleep(0.05)
    assert proc.poll() is None and stored == 2, "the first program should be stored, the second not"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert subprocess.run(cmd + ["--out", str(killed)], capture_output=True).returncode == 0
    assert subprocess.run(cmd + ["--out", str(clean)], capture_output=True).returncode == 0
    with Store(killed / "sweep.sqlite") as a, Store(clean / "sweep.sqlite") as b:
        ra, rb = {r["key"]: r for r in a.rows()}, {r["key"]: r for r in b.rows()}
    assert len(a_keys := list(ra)) == 3 and set(a_keys) == set(rb)   # PoWER: one run per gamma-free key
    for k in ra:
        np.testing.assert_array_equal(ra[k]["result"]["eval_return"], rb[k]["result"]["eval_return"])
        np.testing.assert_array_equal(ra[k]["result"]["theta"], rb[k]["result"]["theta"])


@pytest.mark.slow
def test_one_trace_per_compiled_program_however_many_points(monkeypatch):
    import importlib
    train_mod = importlib.import_module("mcem_jax.training.program")
    from mcem_jax.training.loop import train_grouped

    traces = []
    real = train_mod.make_step

    def counting(run):
        alg, step = real(run)

        def traced(*a):
            traces.append(run.method.name)
            return step(*a)
        return alg, traced

    monkeypatch.setattr(train_mod, "make_step", counting)
    cfg = {"env": {"name": "synthetic"}, "algo": {"rollouts": 6, "T_max": 20, "H": 20},
           "train": {"iterations": 4, "seeds": 2, "eval_steps": 20}}
    runs = [r for _, r in expand(cfg, parse_grid(["algo.gamma=0.8,0.9,0.95", "env.noise=0.003,0.03",
                                                  "algo.name=mcem,power"]))]
    _, programs = train_grouped(runs, progress=False)
    assert programs == 2 and len(runs) == 12
    assert sorted(traces) == ["mcem", "power"]


@pytest.mark.slow
def test_a_config_sweep_table_gives_the_axes_and_the_command_line_adds_to_them(tmp_path, capsys):
    from mcem_jax.experiments.config import load_sweep_grid

    cfg = tmp_path / "grid.toml"
    cfg.write_text(TINY + '[sweep.grid]\n"algo.gamma" = [0.85, 0.95]\n"env.noise" = [0.003, 0.03]\n')
    assert load_sweep_grid(cfg) == {"algo.gamma": [0.85, 0.95], "env.noise": [0.003, 0.03]}
    argv = ["sweep", str(cfg), "--grid", "env.noise=0.01", "--grid", "algo.name=mcem,power",
            "--out", str(tmp_path / "sw"), "--quiet", "--set", "train.iterations=1"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "4 points (4 grid point(s) x 1 variant(s))" in out and "2 compiled program(s)" in out
    with Store(tmp_path / "sw" / "sweep.sqlite") as s:
        got = sorted((r["point"]["algo.gamma"], r["point"]["env.noise"], r["point"]["algo.name"])
                     for r in s.rows())
    # PoWER's two gammas are one run (it reads no gamma): stored once
    assert got == sorted([(g, 0.01, "mcem") for g in (0.85, 0.95)] + [(0.85, 0.01, "power")])
    for text, msg in [('[sweep]\ngrid = 3\n', "sweep.grid must be a table"),
                      ('[sweep]\ngird = {}\n', "sweep.gird.*did you mean 'grid'"),
                      ('[sweep.grid]\n"algo.gamma" = []\n', "non-empty list"),
                      ('[sweep.grid]\ngamma = [0.9]\n', "section.key"),
                      ('[variants.a.sweep.grid]\n"algo.gamma" = [0.9]\n', "whole config")]:
        cfg.write_text(TINY + text)
        with pytest.raises(ConfigError, match=msg):
            load_sweep_grid(cfg)
            load_runs(cfg)


def test_default_sweep_folders_are_new_per_command_and_resumed_by_the_same_command(
        tmp_path, monkeypatch, capsys):
    """runs/sweep-<config>-<time>: another grid gets a folder of its own (no earlier map beside
    its outputs); the same command again resumes its own folder and trains nothing."""
    from mcem_jax.cli import main

    config = Path("configs/synthetic.toml").resolve()
    monkeypatch.chdir(tmp_path)
    common = ["sweep", str(config), "--set", "train.iterations=1", "--seeds", "1", "--quiet"]
    assert main(common + ["--grid", "algo.gamma=0.8,0.9", "--grid", "algo.sigma=0.5,1"]) == 0
    first = sorted((tmp_path / "runs").iterdir())
    assert len(first) == 1 and first[0].name.startswith("sweep-synthetic-")
    assert (first[0] / "heatmap.png").is_file()
    capsys.readouterr()
    assert main(common + ["--grid", "algo.gamma=0.8"]) == 0
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 2
    second = next(f for f in folders if f != first[0])
    assert (second / "points.csv").is_file() and not (second / "heatmap.png").exists()
    capsys.readouterr()
    assert main(common + ["--grid", "algo.gamma=0.8,0.9", "--grid", "algo.sigma=0.5,1"]) == 0
    out = capsys.readouterr().out
    assert f"resuming {Path('runs') / first[0].name}" in out and "0 already" not in out
    assert "4 already in" in out
    assert len(list((tmp_path / "runs").iterdir())) == 2


def test_a_store_row_without_a_result_key_is_one_line(tmp_path, capsys):
    """A store edited by hand (a row without eval_return) is one line naming the file."""
    import json as _json

    out = tmp_path / "sw"
    args = ["sweep", "configs/synthetic.toml", "--set", "train.iterations=1", "--seeds", "1",
            "--out", str(out), "--quiet"]
    assert main(args) == 0
    db = sqlite3.connect(out / "sweep.sqlite")
    (key, result), = db.execute("SELECT key, result FROM points").fetchall()
    res = _json.loads(result)
    del res["eval_return"]
    with db:
        db.execute("UPDATE points SET result = ? WHERE key = ?", (_json.dumps(res), key))
    db.close()
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is garbled (no eval_return)" in err[0], err


def test_auto_pieces_are_sized_by_the_time_a_point_took():
    from mcem_jax.experiments.sweep import PIECE_SECONDS, next_size

    # 0.2 s a point: about a minute is 300 points, as a power of two
    assert next_size(0.2, limit=10 ** 6, left=5000) == 256
    assert next_size(0.2, limit=100, left=5000) == 64          # the memory limit
    assert next_size(0.2, limit=10 ** 6, left=37) == 64         # the last piece pads
    assert next_size(PIECE_SECONDS * 3, limit=10 ** 6, left=50) == 1   # slow points: one
    assert next_size(0.0, limit=512, left=10 ** 6) == 512


def test_a_large_grid_s_curves_are_a_sample_and_say_so(tmp_path):
    from mcem_jax.experiments.sweep import MAX_CURVES, MAX_PANELS, capped

    items = [({"a": a, "b": b}, None) for a in range(20) for b in range(30)]
    shown = capped(items, "a")
    assert len({p["a"] for p, _ in shown}) == MAX_PANELS
    assert len(shown) == MAX_PANELS * MAX_CURVES
    assert {0, 19} <= {p["a"] for p, _ in shown}                # the ends are kept
    assert capped(items[:5], "a") == items[:5]


@pytest.mark.slow
def test_an_auto_sweep_of_many_small_points_grows_its_pieces(tmp_path, capsys):
    from mcem_jax.experiments import sweep as sw

    assert main(["sweep", "configs/synthetic.toml", "--grid",
                 "algo.gamma=" + ",".join(f"{0.5 + 0.01 * i:.2f}" for i in range(40)),
                 "--set", "train.iterations=1", "--seeds", "1", "--out", str(tmp_path / "s"),
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    sizes = [int(line.split(": ")[1].split(" point")[0]) for line in out.splitlines()
             if line.startswith("program 1/1: ")]
    assert sizes[0] == sw.MAX_PIECE_POINTS and max(sizes) > sw.MAX_PIECE_POINTS, sizes
    assert sum(sizes) == 40
    assert "curves.png shows" in out                               # 40 curves: a sample
