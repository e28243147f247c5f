"""Nothing a user ran is lost: output folders are never overwritten unasked, files appear whole
or not at all, the sweep store survives kills and concurrent sweeps, and bad input is one line
with exit code 2."""

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_MCEM as TINY
from helpers import one_error_line

from mcem_jax.cli import main
from mcem_jax.training.files import atomic, output_folder


@pytest.fixture
def cfg(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.mark.slow
def test_an_existing_output_folder_is_never_overwritten_unasked(cfg, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    before = (out / "metrics.csv").read_bytes()
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--set", "train.seed=5"]) == 2
    line = one_error_line(capsys)
    assert "holds a run of another config" in line and "train.seed" in line
    assert "--overwrite" in line
    assert (out / "metrics.csv").read_bytes() == before
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--set", "train.seed=5",
                 "--overwrite"]) == 0
    assert (out / "metrics.csv").read_bytes() != before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]    # no temporary left


def test_default_folders_are_unique_even_in_the_same_second(tmp_path):
    made = {output_folder(None, str(tmp_path / "runs" / "synthetic")) for _ in range(3)}
    assert len(made) == 3 and all(p.is_dir() for p in made)


@pytest.mark.parametrize("make, argv_out, msg", [
    (lambda t: (t / "f").write_text("x"), "f", "is a file"),
    (lambda t: (t / "f").write_text("x"), "f/sub", "a file stands in its path|cannot create"),
])
def test_bad_output_paths_are_one_line(cfg, tmp_path, capsys, make, argv_out, msg):
    import re

    make(tmp_path)
    assert main(["run", str(cfg), "--out", str(tmp_path / argv_out), "--quiet"]) == 2
    assert re.search(msg, one_error_line(capsys))


def test_a_failed_command_removes_the_folder_it_created(cfg, tmp_path, capsys):
    out = tmp_path / "fl"
    assert main(["flights", str(cfg), "--run", str(tmp_path / "nowhere"), "--out", str(out),
                 "--flights", "2", "--steps", "5"]) == 2
    assert "no metrics.csv" in one_error_line(capsys)
    assert not out.exists()


def test_an_interrupted_write_leaves_the_old_file_whole(tmp_path):
    path = tmp_path / "points.csv"
    path.write_text("old,complete\n")
    with pytest.raises(KeyboardInterrupt):
        with atomic(path) as f:
            f.write("new,half")
            raise KeyboardInterrupt                   # a kill in the middle of the write
    assert path.read_text() == "old,complete\n"
    assert os.listdir(tmp_path) == ["points.csv"]


@pytest.mark.slow
def test_a_closed_stdout_is_quiet_and_the_sweep_writes_every_file(cfg, tmp_path):
    out = tmp_path / "sw"
    cmd = (f"{sys.executable} -m mcem_jax.cli sweep {cfg} --grid algo.gamma=0.8,0.85,0.9 "
           f"--out {out} --quiet | head -1")
    proc = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert len((out / "points.csv").read_text().splitlines()) == 1 + 3
    assert (out / "metrics.csv").is_file() and (out / "heatmap.png").stat().st_size > 1000


@pytest.mark.slow
def test_the_store_file_alone_holds_every_point_and_a_corrupt_one_is_one_line(cfg, tmp_path,
                                                                             capsys):
    out = tmp_path / "sw"
    assert main(["sweep", str(cfg), "--grid", "algo.gamma=0.8,0.9", "--out", str(out),
                 "--quiet"]) == 0
    assert not (out / "sweep.sqlite-wal").exists()
    copy = tmp_path / "copy.sqlite"
    copy.write_bytes((out / "sweep.sqlite").read_bytes())
    assert sqlite3.connect(copy).execute("SELECT COUNT(*) FROM points").fetchone()[0] == 2
    (out / "sweep.sqlite").write_bytes(b"garbage" * 100)
    capsys.readouterr()
    assert main(["sweep", str(cfg), "--grid", "algo.gamma=0.8,0.9", "--out", str(out),
                 "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "sweep.sqlite is not a readable sweep store" in line and "move it away" in line


@pytest.mark.slow
def test_two_sweeps_into_one_folder_train_each_point_once(cfg, tmp_path):
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "mcem_jax.cli", "sweep", str(cfg), "--grid",
           "algo.gamma=0.8,0.85,0.9", "--out", str(out), "--quiet"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    trained = [o for o, _ in outs if "trained 3 point(s)" in o]
    assert len(trained) == 1, outs                 # the other found all three stored
    assert sum("3 already in" in o for o, _ in outs) == 1
    rows = sqlite3.connect(out / "sweep.sqlite").execute("SELECT COUNT(*) FROM points")
    assert rows.fetchone()[0] == 3


@pytest.mark.parametrize("sets, msg", [
    # (T_max back at MCEM's default: a key only MCEM reads is refused otherwise)
    (['algo.name="reinforce"', "algo.T_max=100", "algo.max_grad_norm=nan"],
     "algo.max_grad_norm must be finite"),
    (['algo.name="reinforce"', "algo.T_max=100", "algo.lr=inf"], "algo.lr must be finite"),
    (['algo.name="cem"', "algo.T_max=100", "algo.cem_noise=nan"], "algo.cem_noise must be finite"),
    (["env.noise=nan"], "env.noise must be a finite number"),
    (["train.seed=100000000000000000000"], "train.seed must fit in 64 bits"),
    (["train.on_nonfinite=\"skip\""], "train.on_nonfinite must be one of"),
])
def test_nan_inf_and_out_of_range_values_are_refused_before_compiling(cfg, tmp_path, capsys,
                                                                      sets, msg):
    argv = ["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    assert msg in one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_bad_config_files_are_one_line(tmp_path, capsys):
    for content, msg in [(b"\xff\xfe\x00binary", "not a UTF-8 text file"),
                         (b'env = "synthetic"\n', "[env] must be a table")]:
        path = tmp_path / "bad.toml"
        path.write_bytes(content)
        assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
        assert msg in one_error_line(capsys)


def test_drop_with_no_usable_rollout_is_an_error(tmp_path, capsys):
    (tmp_path / "nan_env.py").write_text(
        "import jax.numpy as jnp\nfrom typing import NamedTuple\nfrom mcem_jax import Env\n"
        "class P(NamedTuple):\n    x: float = 0.0\n"
        "ENV = Env(name='nan', reset=lambda k, p: (jnp.zeros(()), jnp.ones(1)),\n"
        "          step=lambda s, a, k, p: (s, jnp.full((1,), jnp.nan), jnp.ones(1),\n"
        "                                   jnp.bool_(False)), params_type=P, obs_size=1,\n"
        "          action_size=1)\n")
    cfg = tmp_path / "nan.toml"
    cfg.write_text(TINY.replace('name = "synthetic"', 'name = "nan_env:ENV"')
                   + 'on_nonfinite = "drop"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "none was left to learn from" in one_error_line(capsys)


def test_plot_titles_name_the_method_that_ran(cfg):
    from argparse import Namespace

    from mcem_jax.cli.common import _title
    from mcem_jax.experiments.config import load_runs

    runs = load_runs({"title": "MCEM on the synthetic problem", "algo": {"name": "reinforce"}})
    assert _title(runs, Namespace(config=str(cfg))) == "MCEM on the synthetic problem [reinforce]"


@pytest.mark.slow
@pytest.mark.parametrize("config", ["synthetic.toml", "robba.toml"])
def test_flights_work_for_every_environment(config, tmp_path, capsys):
    cfg = Path(__file__).resolve().parents[1] / "configs" / config
    out = tmp_path / "fl"
    assert main(["flights", str(cfg), "--flights", "3", "--steps", "40", "--out", str(out)]) == 0
    assert "score" in capsys.readouterr().out
    assert (out / "flight.png").stat().st_size > 5000 and (out / "flights.json").is_file()


def test_bad_flights_input_is_one_line(cfg, tmp_path, capsys):
    for argv, msg in [(["--flights", "0"], "--flights must be in 1..2147483647, got 0"),
                      (["--steps", "-10"], "--steps must be in 1..2147483647, got -10"),
                      (["--steps", "2147483648"], "--steps must be in 1..2147483647"),
                      (["--seed", str(2**64)], "--seed must fit in 64 bits"),
                      (["--flights", "x"], "argument --flights: invalid int value: 'x'")]:
        assert main(["flights", str(cfg), "--out", str(tmp_path / "o"), *argv]) == 2
        assert msg in one_error_line(capsys)
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.csv").write_text("garbage\x00,\n1,2\n")
    assert main(["flights", str(cfg), "--run", str(run), "--out", str(tmp_path / "o"),
                 "--flights", "2", "--steps", "5"]) == 2
    assert "not a metrics.csv written by" in one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_an_out_folder_that_cannot_be_made_is_one_line(cfg, tmp_path, capsys):
    # root may write anywhere a mode bit forbids; /sys refuses even root
    if not os.path.isdir("/sys") or os.access("/sys", os.W_OK) and not os.path.ismount("/sys"):
        pytest.skip("no read-only /sys here")
    out = Path("/sys/mcem_jax_out")
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 2
    line = one_error_line(capsys)
    assert line.startswith(f"mcem-jax: error: --out {out}: cannot create it"), line
    assert not out.exists()


@pytest.mark.slow
def test_the_ablation_study_runs_and_its_verdicts_are_its_numbers(tmp_path):
    """scripts/mcem_ablations.py on one problem, a few iterations: its tables, heatmaps and
    the verdict lines, each a difference of two of its rows."""
    import json
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "scripts" / "mcem_ablations.py"), "--only",
           "synthetic 0.01", "--iterations", "3", "--seeds", "2", "--out", str(tmp_path)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=root)
    # the same command again resumes: the problem it finished is kept, not rerun
    again = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=root)
    assert "synthetic 0.01: kept" in again.stdout
    rep = json.loads((tmp_path / "ablations_results.json").read_text())
    block = rep["problems"]["synthetic 0.01"]
    assert set(block["ablations"]) == {"MCEM", "fixed horizon", "uniform b(t)",
                                       "ranked by return", "ranked detrended", "PoWER"}
    assert set(block["tuning"]) == {"MCEM", "PoWER", "CEM", "eNAC"}
    for t in block["tuning"].values():
        g = np.asarray(t["grid"])
        assert g.shape == (3, 3) and list(np.unravel_index(np.argmax(g), g.shape)) == t["best_at"]
    page = (tmp_path / "ablations_results.md").read_text()
    assert (tmp_path / "img" / "ablations_synthetic_001.png").is_file()
    ab = block["ablations"]
    line = re.search(r"PoWER (ahead of|behind) MCEM by ([\d.]+)", page)
    assert line and abs(float(line.group(2)) - abs(ab["PoWER"]["final_mean"]
                                                   - ab["MCEM"]["final_mean"])) < 0.006
    # --sections tuning reruns only the tuning: the ablations are those on disk, with what
    # made them
    tuned = subprocess.run(cmd + ["--sections", "tuning"], check=True, capture_output=True,
                           text=True, cwd=root)
    assert "synthetic 0.01: MCEM: default" in tuned.stdout
    assert "fixed horizon:" not in tuned.stdout
    after = json.loads((tmp_path / "ablations_results.json").read_text())["problems"]
    assert after["synthetic 0.01"]["ablations"] == ab
    assert after["synthetic 0.01"]["ablations_made_by"]["command"] == rep["command"]
    assert "Its ablations made by" in (tmp_path / "ablations_results.md").read_text()
    # a problem without ablations on disk: one line naming it, exit 2, before anything trains
    # (not even the problem before it, which has its ablations)
    bad = subprocess.run([sys.executable, str(root / "scripts" / "mcem_ablations.py"), "--only",
                          "synthetic 0.01", "synthetic 0.03", "--sections", "tuning", "--out",
                          str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert bad.returncode == 2, bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "'synthetic 0.03'" in bad.stderr
    assert "synthetic 0.01:" not in bad.stdout


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_written_whole_honour_the_umask(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        with atomic(tmp_path / "f.csv") as f:
            f.write("x\n")
    finally:
        os.umask(old)
    assert (tmp_path / "f.csv").stat().st_mode & 0o777 == mode
    assert list(tmp_path.iterdir()) == [tmp_path / "f.csv"]      # no temporary file left
