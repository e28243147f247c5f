"""What a first hour in a fresh clone and hostile cases found (issue 44): each case here failed
on the commit before its fix."""

import os
import signal

import pytest
from helpers import TINY_MCEM

from mcem_jax.cli import main


def test_a_signal_that_stopped_an_in_process_command_goes_on_to_the_caller(tmp_path,
                                                                          monkeypatch, capsys):
    """``main([...])`` called from Python (a test, a notebook): SIGTERM arriving mid-run still
    checkpoints and gives the one line, and then reaches the caller's own handler (pytest under
    ``timeout`` stops instead of reporting one failed test and going on)."""
    from mcem_jax.training import loop

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM.replace("iterations = 2", "iterations = 4"))
    real = loop.signals.check

    sent = []

    def check(*seen):
        if not sent:                                  # lands after the loop read the flag
            sent.append(os.kill(os.getpid(), signal.SIGTERM))
        real(*seen)
    monkeypatch.setattr(loop.signals, "check", check)
    got = []
    old = signal.signal(signal.SIGTERM, lambda s, f: got.append(s))
    try:
        code = main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"])
    finally:
        signal.signal(signal.SIGTERM, old)
    assert code == 143
    assert "stopped by SIGTERM" in capsys.readouterr().err
    assert got == [signal.SIGTERM]
    # the loop kept a checkpoint for it before stopping, though it landed after the read
    assert list((tmp_path / "o" / "checkpoints").glob("*.it-*.npz"))


def test_ctrl_c_in_a_command_that_keeps_nothing_reaches_the_caller(tmp_path, monkeypatch,
                                                                  capsys):
    """A KeyboardInterrupt outside the checkpointed loop (here, while the config is read) is
    the one line for the command line, and goes on as KeyboardInterrupt to a Python caller."""
    import mcem_jax.cli.run as cli_run

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(cli_run, "load_runs", interrupted)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM)
    # the caller's handler is Python's default here, whatever an earlier test left installed
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"])
    finally:
        signal.signal(signal.SIGINT, before)
    assert "stopped by SIGINT" in capsys.readouterr().err


def test_the_own_problem_pages_ask_reducer_tell_method_runs_as_printed(tmp_path, monkeypatch):
    """docs/own_problem.md's ask/reducer/tell method is the whole file it names (it printed
    only ``make()``, and copied as printed failed with ``NameError: RWConfig``); copied from
    the page into a module of a user's own, it registers a method that ``run`` trains."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    page = (root / "docs" / "own_problem.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", page, re.S)
                 if "def make(env, policy, config: RWConfig)" in b)
    assert block == (root / "tests" / "user_problem" / "reward_weighted.py").read_text()
    (tmp_path / "my_rw.py").write_text(block.replace('name="reward_weighted"', 'name="my_rw"'))
    cfg = tmp_path / "rw.toml"
    cfg.write_text('[env]\nname = "synthetic"\n[algo]\nname = "my_rw:METHOD"\nrollouts = 6\n'
                   'T = 10\n[train]\niterations = 2\nseeds = 1\neval_rollouts = 2\n'
                   'eval_steps = 10\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    assert (tmp_path / "o" / "metrics.csv").is_file()


def test_a_rerun_that_resumes_says_so(tmp_path, monkeypatch, capsys):
    """A rerun that resumes says from which iteration and which checkpoint (it printed what a
    fresh run prints), and that a finished variant is not trained again."""
    import re

    from mcem_jax.training import loop, signals

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM.replace("iterations = 2", "iterations = 4"))
    out = tmp_path / "o"
    # the caller's handler is Python's own (2026-12-22: once, in the slow tier, the SIGINT
    # raised again did not raise here; whatever an earlier test on the worker left, this test
    # is about the default handler)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with monkeypatch.context() as m:              # stopped after the first iteration
            m.setattr(loop.signals, "requested", lambda: signal.SIGINT)
            with pytest.raises(KeyboardInterrupt):
                main(["run", str(cfg), "--out", str(out), "--quiet"])
    finally:
        signal.signal(signal.SIGINT, before)
    assert signals.requested() is None
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"\] resuming from iteration 1 of 4 \(checkpoint of "
                     r"20\d\d-\d\d-\d\d \d\d:\d\d:\d\d\)", err), err
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    assert "finished before this command" in capsys.readouterr().err


def test_a_sweeps_count_of_points_to_run_says_why_it_is_fewer(tmp_path):
    """``12 points ... 9 to run`` with nothing stored said nothing of the 3 others: points that
    resolve as another does (a grid key their method does not read) are named as such."""
    from mcem_jax.experiments.sweep import run_sweep

    said = []
    cfg = {"env": {"name": "synthetic"}, "algo": {"name": "power", "rollouts": 4, "H": 8},
           "train": {"iterations": 1, "seeds": 1, "eval_rollouts": 1, "eval_steps": 8}}
    run_sweep(cfg, {"algo.gamma": [0.8, 0.9, 0.95]}, out=tmp_path / "sw", progress=False,
              log=said.append)
    first = said[0]
    assert "3 points" in first and ("2 of them the same training as another point (a grid key "
                                    "their method does not read), so 1 to train") in first, first
    assert "0 already in" in first and "1 to run" in first, first


def test_export_and_test_write_a_new_folder_inside_the_run_as_the_readme_says(tmp_path,
                                                                            capsys, monkeypatch):
    """The README said every command writes a fresh folder, while ``export`` and ``test``
    write into the run folder: the README now says where each writes, and that is where they
    write, a folder of their own that a second command does not overwrite unasked."""
    from pathlib import Path

    from helpers import one_error_line

    readme = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())
    assert "`test` and `export` inside the run they read (`RUN/test-<models>/`, `RUN/export/`)" \
        in readme
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM)
    run = tmp_path / "r"
    assert main(["run", str(cfg), "--out", str(run), "--quiet"]) == 0
    before = sorted(p.name for p in run.iterdir())
    models = tmp_path / "noises.csv"
    models.write_text("noise\n0.0\n0.02\n")
    assert main(["export", str(run)]) == 0
    assert main(["test", str(run), "--models", str(models), "--episodes", "1"]) == 0
    assert sorted(p.name for p in run.iterdir()) == sorted(before + ["export", "test-noises"])
    capsys.readouterr()
    assert main(["export", str(run)]) == 2
    assert str(run / "export") in one_error_line(capsys)
    # a full disk in a new folder: the folder goes, and the line no longer says files are kept
    from helpers import full_disk
    full_disk(monkeypatch, "controllers.npz")
    assert main(["export", str(run), "--out", str(tmp_path / "e2")]) == 2
    line = one_error_line(capsys)
    assert "controllers.npz" in line and "are kept" not in line, line
    assert not (tmp_path / "e2").exists()


def _checkpointed(tmp_path):
    """A tiny run trained with a checkpoint after every iteration (the last two kept), and
    the checkpoints' folder."""
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.training.checkpoint import Checkpoints
    from mcem_jax.training.loop import train

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM.replace("iterations = 2", "iterations = 3"))
    run = load_runs(str(cfg))[0]
    folder = tmp_path / "ck"
    ck = Checkpoints(folder, every=0.0)
    train(run, progress=False, checkpoint=ck)
    return run, folder, sorted(folder.glob("*.it-*.npz"))


def _rewritten(path, **change):
    import json

    import numpy as np

    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"]))
    for k, v in change.items():
        if k == "meta":
            meta.update(v)
        else:
            data[k] = v(data[k])
    data["meta"] = np.asarray(json.dumps(meta))
    np.savez(path, **data)


@pytest.mark.parametrize("damage", ["more iterations than rows", "NaN theta", "a folder"])
def test_a_damaged_latest_checkpoint_falls_back_to_the_one_before(tmp_path, damage):
    """Each was a traceback (an IndexError rebuilding the rows outside the loader's try; an
    IsADirectoryError in forget() after training) or a rerun that failed every time (NaN)."""
    import numpy as np

    from mcem_jax.training.checkpoint import Checkpoints

    run, folder, files = _checkpointed(tmp_path)
    older, latest = files[-2], files[-1]
    if damage == "more iterations than rows":
        _rewritten(latest, meta={"iteration": 99})
    elif damage == "NaN theta":
        _rewritten(latest, **{"state/theta": lambda x: np.full_like(x, np.nan)})
    else:
        latest.unlink()
        latest.mkdir()
    ck = Checkpoints(folder)
    template = _template(run)
    got = ck.load(run.name, [run], template)
    assert got is not None and ck.loaded == older, (got, ck.loaded)
    assert got[0] == int(older.name.split(".it-")[1][:9]) and len(got[2]) == got[0]
    ck.forget(run.name)                               # after training: no traceback
    assert not older.exists()


def _template(run):
    """A state of the run's members' structure (what the loop hands the loader)."""
    import jax
    import jax.numpy as jnp

    alg = run.method.make(run.env, run.policy, run.config)
    one = alg.init(jnp.asarray(run.theta0, jnp.result_type(float)))
    return jax.tree.map(lambda x: jnp.stack([x] * run.seeds), one)


def test_a_checkpoints_path_that_is_a_file_is_one_line(tmp_path, capsys):
    from helpers import one_error_line

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM)
    out = tmp_path / "o"
    out.mkdir()
    (out / "checkpoints").write_text("not a folder")
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--overwrite"]) == 2
    line = one_error_line(capsys)
    assert str(out / "checkpoints") in line and "is a file" in line, line


def _session_told(tmp_path, n: int = 1):
    """A session of the synthetic config with ``n`` iterations told; its folder."""
    import json
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "configs" / "synthetic.toml"
    folder = tmp_path / "s"
    assert main(["ask", str(folder), "--config", str(cfg)]) == 0
    for i in range(n):
        plan = json.loads((folder / "plan.json").read_text())
        (tmp_path / "r.json").write_text(json.dumps(
            dict(iteration=i, rewards=[[0.5] * (h + 1) for h in plan["horizons"]])))
        assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 0
        assert main(["ask", str(folder)]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    (tmp_path / "r.json").write_text(json.dumps(
        dict(iteration=n, rewards=[[0.5] * (h + 1) for h in plan["horizons"]])))
    return folder, cfg


def test_a_full_disk_in_tell_changes_neither_the_state_nor_the_metrics(tmp_path, monkeypatch,
                                                                      capsys):
    """``tell`` rewrote metrics.csv, then failed to write state.npz: the two disagreed."""
    from helpers import full_disk, one_error_line

    folder, _ = _session_told(tmp_path)
    before = {n: (folder / n).read_bytes() for n in ("metrics.csv", "state.npz")}
    victims = full_disk(monkeypatch, "state.npz")
    capsys.readouterr()
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 2
    line = one_error_line(capsys)
    assert "state.npz" in line and "No space left" in line, line
    assert {n: (folder / n).read_bytes() for n in before} == before
    assert not list(folder.glob(".*.tmp"))                                # no temporary left
    victims.clear()
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 0     # and it tells later


def test_ask_with_a_config_on_a_session_whose_config_is_gone_keeps_its_state(tmp_path, capsys):
    """With config.toml deleted, ``ask --config`` (the advice its error gave) started a fresh
    session over state.npz: the told iterations were gone."""
    from helpers import one_error_line

    folder, cfg = _session_told(tmp_path, n=2)
    state = (folder / "state.npz").read_bytes()
    (folder / "config.toml").unlink()
    capsys.readouterr()
    assert main(["ask", str(folder), "--config", str(cfg)]) == 2
    line = one_error_line(capsys)
    assert "state.npz (2 iteration(s) told) but no config.toml" in line, line
    assert (folder / "state.npz").read_bytes() == state


def test_a_missing_state_file_is_named_as_missing(tmp_path, capsys):
    """It was 'not a session state file (FileNotFoundError)'."""
    from helpers import one_error_line

    folder, _ = _session_told(tmp_path)
    (folder / "state.npz").unlink()
    capsys.readouterr()
    assert main(["ask", str(folder)]) == 2
    line = one_error_line(capsys)
    assert "state.npz is missing" in line and "FileNotFoundError" not in line, line


def test_a_full_disk_in_the_sweeps_store_is_one_line(tmp_path, monkeypatch, capsys):
    """``sqlite3.OperationalError: database or disk is full`` in ``store.put_many`` was a
    traceback."""
    import sqlite3

    import mcem_jax.experiments.store as store
    from helpers import one_error_line

    real = sqlite3.connect

    class Full:
        def __init__(self, db):
            self.db = db

        def __getattr__(self, name):
            return getattr(self.db, name)

        def __enter__(self):
            return self.db.__enter__()

        def __exit__(self, *exc):
            return self.db.__exit__(*exc)

        def executemany(self, sql, rows):
            raise sqlite3.OperationalError("database or disk is full")
    monkeypatch.setattr(store.sqlite3, "connect", lambda *a, **k: Full(real(*a, **k)))
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MCEM)
    capsys.readouterr()
    assert main(["sweep", str(cfg), "--grid", "algo.gamma=0.8,0.9", "--out",
                 str(tmp_path / "sw"), "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "database or disk is full" in line and "sweep.sqlite" in line, line


@pytest.mark.parametrize("extra", [{"faild": [True]}, {"padding": "x" * 1000}])
def test_a_results_file_with_a_key_it_has_no_use_for_is_refused_naming_it(tmp_path, capsys,
                                                                         extra):
    """``"faild": [...]`` (a misspelt ``failed``: its rollouts would be learned from) and a
    padding key were accepted without a word."""
    import json

    from helpers import one_error_line

    folder, _ = _session_told(tmp_path, n=0)
    results = json.loads((tmp_path / "r.json").read_text())
    (tmp_path / "r.json").write_text(json.dumps(dict(results, **extra)))
    state = (folder / "state.npz").read_bytes()
    capsys.readouterr()
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 2
    line = one_error_line(capsys)
    assert f"unknown key(s) '{next(iter(extra))}'" in line and len(line) < 300, line
    assert (folder / "state.npz").read_bytes() == state


def _one_line_refusal(tmp_path, capsys, config: str, args=(), files=None) -> str:
    from helpers import one_error_line

    for name, text in (files or {}).items():
        path = tmp_path / name
        if text is None:
            path.mkdir()
        else:
            path.write_bytes(text if isinstance(text, bytes) else text.encode())
    cfg = tmp_path / "c.toml"
    cfg.write_text(config)
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet", *args]) == 2
    return one_error_line(capsys)


RANDOMIZED = TINY_MCEM.replace("[algo]", "[env.randomize]\n{}\n[algo]")


@pytest.mark.parametrize("entry, files, message", [
    # bounds that overflow float32 passed validation and failed after compiling, unnamed
    ("noise = { uniform = [0.0, 1e300] }", None,
     "env.randomize.noise.uniform: 1e+300 does not fit in float32"),
    ('models = "big.csv"', {"big.csv": "noise\n1e308\n"},
     "model row 1, noise: 1e+308 does not fit in float32"),
    # a folder was "no such file"
    ('models = "winds"', {"winds": None}, "is a folder: give a file of models"),
])
def test_models_and_bounds_out_of_float32_or_not_files_are_named(tmp_path, capsys, entry,
                                                                 files, message):
    line = _one_line_refusal(tmp_path, capsys, RANDOMIZED.format(entry), files=files)
    assert message in line, line


def test_a_csv_of_models_with_a_byte_order_mark_is_read(tmp_path):
    """A spreadsheet's UTF-8 CSV starts with a BOM, which made the first name unknown."""
    from mcem_jax.core.randomize import read_models
    from mcem_jax.experiments.registry import get_env

    env = get_env("synthetic")
    path = tmp_path / "m.csv"
    path.write_bytes("\ufeffnoise\n0.01\n0.02\n".encode("utf-8"))
    got = read_models(path, env, env.make_params())
    assert list(got) == ["noise"] and got["noise"].tolist() == [0.01, 0.02]


def test_a_models_path_given_with_set_says_where_it_was_looked_for(tmp_path, capsys,
                                                                   monkeypatch):
    """A ``--set`` path is the shell's (relative to the working directory), a config's own is
    beside the config; the error said only 'no such file'."""
    monkeypatch.chdir(tmp_path)
    line = _one_line_refusal(tmp_path, capsys, TINY_MCEM,
                             ["--set", 'env.randomize.models="nowhere.csv"'])
    assert str(tmp_path / "nowhere.csv") in line and "working directory" in line, line


@pytest.mark.parametrize("policy, message", [
    ('[policy]\nname = "mlp"\nseed = -1\n', "policy.seed must be an integer in 0..2^63-1"),
    # tried a 74.5 GiB allocation before its refusal
    ('[policy]\nname = "mlp"\nhidden = [100000, 100000]\n',
     "policy.hidden = [100000, 100000] (10,000,"),
])
def test_policy_values_are_refused_naming_the_key_before_anything_is_built(
        tmp_path, capsys, monkeypatch, policy, message):
    monkeypatch.setenv("MCEM_JAX_MEMORY", "8GiB")
    line = _one_line_refusal(tmp_path, capsys, TINY_MCEM.replace("[algo]", policy + "[algo]"))
    assert message in line, line


def test_a_lock_that_is_a_folder_is_named(tmp_path, capsys):
    from pathlib import Path

    from helpers import one_error_line

    cfg = Path(__file__).resolve().parents[1] / "configs" / "synthetic.toml"
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / ".lock").mkdir()
    capsys.readouterr()
    assert main(["ask", str(folder), "--config", str(cfg)]) == 2
    line = one_error_line(capsys)
    assert str(folder / ".lock") in line, line


def test_a_steady_state_rate_the_page_cannot_stand_behind_is_marked_not_judged(monkeypatch):
    """bench.py's steady state is a difference of two noisy walls: on a loaded machine it
    printed 1.42e8 steps/s, 2322% of the C reference, as met. Interleaved pairs now give a
    rate each; pairs that disagree, a longer run not slower, or a rate above C on every core
    are marked and not judged."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    import bench

    assert bench.steady_doubt([9.0e6, 9.5e6, 1.0e7], 1.6e7) is None
    assert "disagree" in bench.steady_doubt([9.0e6, 2.5e7, 1.0e7], 1.6e7)
    assert "not slower" in bench.steady_doubt([9.0e6, float("inf")], 1.6e7)
    assert "above the C reference" in bench.steady_doubt([1.42e8, 1.40e8, 1.41e8], 6.1e6)
    row = dict(case="mcem-jax run configs/synthetic.toml", steps_per_s=1.42e8,
               c_steps_per_s=6.1e6, doubt=bench.steady_doubt([1.42e8, 1.4e8], 6.1e6))
    (text, result, met), = [r for r in bench.target_rows({"steady": [row]}) if "steady" in r[0]]
    assert met is None and "not judged" in result, (text, result, met)
