"""Nothing lost on long work: a killed or interrupted run resumes with the numbers of one never
killed; signals keep the work and say how to go on; a full disk is one line and keeps what was
written; two tells of one session never both count."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import full_disk

from mcem_jax.cli import main

ROOT = Path(__file__).resolve().parents[1]
# long enough to be killed in the middle of, short to compile (the compilation cache is shared)
RUN = ["run", str(ROOT / "configs" / "fig3_2.toml"), "--set", "train.iterations=600",
       "--seeds", "2", "--set", "train.checkpoint_every=0.2", "--quiet"]


def _cli(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "mcem_jax.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(predicate, timeout=300.0):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("the moment to kill at never came")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The metrics of a run never killed."""
    out = tmp_path_factory.mktemp("ref") / "run"
    done = subprocess.run([sys.executable, "-m", "mcem_jax.cli", *RUN, "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return (out / "metrics.csv").read_text()


MOMENTS = {
    # config.toml written, nothing trained yet: the compile
    "compiling": lambda out: (out / "config.toml").exists(),
    # a checkpoint of the first variant in progress
    "mid-training": lambda out: any((out / "checkpoints").glob("*.it-*.npz")),
    # a variant finished and the next one under way
    "between variants": lambda out: (out / "metrics.csv").exists(),
    # a checkpoint file being written (its temporary file is there)
    "writing a checkpoint": lambda out: any((out / "checkpoints").glob(".*.tmp")),
    # training over, the final files being written
    "writing the final files": lambda out: len(list((out / "checkpoints").glob("*.done.npz"))) == 4,
}


@pytest.mark.slow
@pytest.mark.parametrize("moment", list(MOMENTS))
def test_a_run_killed_at_any_moment_resumes_to_the_numbers_of_one_never_killed(
        tmp_path, reference, moment):
    out = tmp_path / "run"
    proc = _cli(RUN + ["--out", str(out)])
    try:
        _wait_for(lambda: MOMENTS[moment](out) or proc.poll() is not None)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    again = subprocess.run([sys.executable, "-m", "mcem_jax.cli", *RUN, "--out", str(out)],
                           cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert (out / "metrics.csv").read_text() == reference
    assert not list(out.glob(".*.tmp")) and not list((out / "checkpoints").glob(".*.tmp"))


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_checkpoints_says_how_to_resume_and_the_rerun_ends_the_same(
        tmp_path, reference, sig, code):
    out = tmp_path / "run"
    proc = _cli(RUN + ["--out", str(out)])
    _wait_for(lambda: MOMENTS["mid-training"](out) or proc.poll() is not None)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == code, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"rerun with --out {out} to resume" in lines[0], lines
    assert any((out / "checkpoints").glob("*.npz"))
    again = subprocess.run([sys.executable, "-m", "mcem_jax.cli", *RUN, "--out", str(out)],
                           cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert (out / "metrics.csv").read_text() == reference


@pytest.mark.slow
def test_a_sweep_killed_inside_a_long_point_resumes_from_its_checkpoint(tmp_path):
    args = ["sweep", str(ROOT / "configs" / "synthetic.toml"), "--grid", "algo.gamma=0.8,0.9",
            "--set", "train.iterations=1500", "--seeds", "2", "--set",
            "train.checkpoint_every=0.2", "--quiet"]
    ref = subprocess.run([sys.executable, "-m", "mcem_jax.cli", *args, "--out",
                          str(tmp_path / "ref")], cwd=ROOT, capture_output=True, text=True)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "sw"
    proc = _cli(args + ["--out", str(out)])
    try:
        _wait_for(lambda: any((out / "checkpoints").glob("piece-*.npz"))
                  or proc.poll() is not None)
        resumed_from = sorted((out / "checkpoints").glob("piece-*.npz"))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    assert resumed_from, "the piece never checkpointed"
    again = subprocess.run([sys.executable, "-m", "mcem_jax.cli", *args, "--out", str(out)],
                           cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert (out / "metrics.csv").read_text() == (tmp_path / "ref" / "metrics.csv").read_text()
    assert not list((out / "checkpoints").glob("piece-*"))     # stored, so forgotten


def test_another_config_s_checkpoint_is_refused_naming_the_first_differing_key(tmp_path,
                                                                               capsys):
    out = tmp_path / "run"
    base = ["run", str(ROOT / "configs" / "synthetic.toml"), "--set", "train.iterations=2",
            "--seeds", "1", "--out", str(out), "--quiet"]
    assert main(base) == 0
    first = (out / "metrics.csv").read_text()
    capsys.readouterr()
    assert main(base + ["--set", "algo.gamma=0.9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "first difference: variants.main.algo.gamma" in err[0], err
    capsys.readouterr()
    land = tmp_path / "land"
    assert main(["landscape", str(ROOT / "configs" / "fig3_10.toml"), "--no-paths", "--set",
                 "landscape.grid=[3,3]", "--set", "landscape.rollouts=1", "--out", str(land),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["run", str(ROOT / "configs" / "fig3_10.toml"), "--out", str(land),
                 "--quiet"]) == 2                               # not into a landscape's folder
    assert "first difference: landscape" in capsys.readouterr().err
    assert main(base) == 0                                    # the same config: it resumes
    assert (out / "metrics.csv").read_text() == first
    # the log keys change no number: a rerun that only watches differently resumes too
    assert main(base + ["--set", "train.progress_every=5"]) == 0


def test_a_corrupt_latest_checkpoint_falls_back_to_the_one_before(tmp_path):
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.training.checkpoint import Checkpoints

    run = load_runs(ROOT / "configs" / "synthetic.toml")[0]
    ck = Checkpoints(tmp_path, every=0.0)
    state = {"theta": np.arange(6.0).reshape(3, 2)}
    rows = [[{"eval_return": np.ones(3)}], [{"eval_return": np.zeros(3)}]]
    ck.save(run.name, [run], 1, state, rows[:1])
    ck.save(run.name, [run], 2, {"theta": state["theta"] + 1}, rows)
    ck.save(run.name, [run], 3, {"theta": state["theta"] + 2}, rows + rows[:1])
    files = sorted(tmp_path.glob("*.it-*.npz"))
    assert [f.name for f in files] == ["main.it-000000002.npz", "main.it-000000003.npz"]
    files[-1].write_bytes(files[-1].read_bytes()[:100])          # the latest, truncated
    it, got, got_rows = ck.load(run.name, [run], state)
    assert it == 2 and len(got_rows) == 2
    np.testing.assert_array_equal(got["theta"], state["theta"] + 1)
    other = load_runs(ROOT / "configs" / "synthetic.toml", ["algo.gamma=0.9"])[0]
    assert ck.load(other.name, [other], state) is None         # another config's: not used


@pytest.mark.parametrize("victim", ["learning_curve.png", "metrics.csv"])
def test_a_full_disk_in_run_is_one_line_and_keeps_what_was_written(tmp_path, monkeypatch,
                                                                    capsys, victim):
    victims = full_disk(monkeypatch, victim)
    out = tmp_path / "run"
    code = main(["run", str(ROOT / "configs" / "synthetic.toml"), "--set", "train.iterations=2",
                 "--seeds", "1", "--out", str(out), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot write {out / victim}" in err[0], err
    assert "No space left on device" in err[0]
    assert not list(out.glob(".*.tmp"))
    # the finished training is kept: its checkpoint, and metrics.csv unless that was the victim
    assert (out / "checkpoints" / "main.done.npz").is_file()
    if victim == "learning_curve.png":
        assert len((out / "metrics.csv").read_text().splitlines()) == 4
    victims.clear()
    assert main(["run", str(ROOT / "configs" / "synthetic.toml"), "--set", "train.iterations=2",
                 "--seeds", "1", "--out", str(out), "--quiet"]) == 0   # and it resumes
    assert (out / "learning_curve.png").is_file()


def test_a_full_disk_in_sweep_and_tell_is_one_line(tmp_path, monkeypatch, capsys):
    victims = full_disk(monkeypatch, "points.csv", "state.npz")
    out = tmp_path / "sw"
    assert main(["sweep", str(ROOT / "configs" / "synthetic.toml"), "--grid",
                 "algo.gamma=0.8,0.9", "--set", "train.iterations=1", "--seeds", "1",
                 "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write" in err[0] and "points.csv" in err[0], err
    assert (out / "sweep.sqlite").is_file()                       # the store is kept
    victims.clear()
    assert main(["ask", str(tmp_path / "s"), "--config",
                 str(ROOT / "configs" / "synthetic.toml")]) == 0
    plan = json.loads((tmp_path / "s" / "plan.json").read_text())
    before = (tmp_path / "s" / "state.npz").read_bytes()
    (tmp_path / "r.json").write_text(json.dumps(
        dict(iteration=0, rewards=[[0.5] * (h + 1) for h in plan["horizons"]])))
    victims.add("state.npz")
    capsys.readouterr()
    assert main(["tell", str(tmp_path / "s"), str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write" in err[0] and "state.npz" in err[0], err
    assert (tmp_path / "s" / "state.npz").read_bytes() == before  # the session is unchanged


def test_two_tells_of_one_session_at_once_count_once(tmp_path):
    folder = tmp_path / "s"
    assert main(["ask", str(folder), "--config", str(ROOT / "configs" / "synthetic.toml")]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    (tmp_path / "r.json").write_text(json.dumps(
        dict(iteration=0, rewards=[[0.5] * (h + 1) for h in plan["horizons"]])))
    procs = [_cli(["tell", str(folder), str(tmp_path / "r.json")]) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], outs
    told = [o for (o, e), p in zip(outs, procs) if p.returncode == 0][0]
    refused = [e for (o, e), p in zip(outs, procs) if p.returncode == 2][0]
    assert "iteration 0 told" in told
    assert "no plan is pending" in refused.strip().splitlines()[-1]
    rows = (folder / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3                                      # header, iteration 0, current


@pytest.mark.slow
@pytest.mark.parametrize("config", ["configs/fig3_2.toml", "configs/cartpole.toml"],
                         ids=["compiled", "gymnasium"])
def test_interrupted_training_resumes_in_process_to_the_same_numbers(tmp_path, config):
    """SIGINT's flag raised from inside the loop (a watch at iteration 2): training saves a
    checkpoint and stops; training again from it gives an uninterrupted run's arrays."""
    from helpers import trained_after_an_interrupt

    from mcem_jax.experiments.config import load_runs
    from mcem_jax.training.loop import train

    if "cartpole" in config:
        pytest.importorskip("gymnasium")
    sets = ["train.iterations=5", "train.seeds=2", "algo.rollouts=4", "train.eval_rollouts=2"]
    if "cartpole" in config:
        sets += ["algo.H=30", "train.eval_steps=30"]
    run = load_runs(ROOT / config, sets)[-1]
    whole = train(run, progress=False)
    resumed, left = trained_after_an_interrupt(run, tmp_path)
    assert left
    for key in ("eval_return", "explore_return", "theta", "rollouts", "env_steps"):
        np.testing.assert_array_equal(resumed[key], whole[key], err_msg=key)


def test_a_session_metrics_file_that_is_not_utf8_is_one_line(tmp_path, capsys):
    folder = tmp_path / "s"
    assert main(["ask", str(folder), "--config", str(ROOT / "configs" / "synthetic.toml")]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    (folder / "metrics.csv").write_bytes(b"\xff\xfe not text")
    (tmp_path / "r.json").write_text(json.dumps(
        dict(iteration=0, rewards=[[0.5] * (h + 1) for h in plan["horizons"]])))
    capsys.readouterr()
    before = (folder / "state.npz").read_bytes()
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a session metrics.csv" in err[0], err
    assert (folder / "state.npz").read_bytes() == before
