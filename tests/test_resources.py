"""Resources are checked before the long part: a program that does not fit memory is one line
naming the sizes to lower; a long iteration is announced with an estimate; a long wait prints a
line every few seconds."""

import jax
import jax.numpy as jnp
import pytest
from helpers import TINY_MCEM as TINY
from helpers import one_error_line

from mcem_jax.cli import main
from mcem_jax.experiments.config import load_runs
from mcem_jax.training import resources
from mcem_jax.training.loop import train


@pytest.fixture
def cfg(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


def test_an_array_past_2_to_the_62_is_refused_before_xla_sees_it():
    # XLA aborts the whole process on such a shape; the check reads the traced program
    traced = jax.jit(lambda x: jnp.zeros((2**31, 2**31, 2)) + x).trace(1.0)
    with pytest.raises(resources.ResourceError, match="too large for any machine: lower N"):
        resources.check_arrays(traced, jax.devices()[:1], "f", "N")
    small = jax.jit(lambda x: jnp.zeros((1000,)) + x).trace(1.0)
    resources.check_arrays(small, jax.devices()[:1], "f", "N")


def test_memory_analysis_counts_the_buffers():
    x = jnp.zeros((1_000_000,), jnp.float32)
    compiled = jax.jit(lambda x: x * 2).lower(x).compile()
    assert resources.needed(compiled) >= 8_000_000          # argument and output


def test_a_billion_rollouts_is_refused_before_running(cfg, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["run", str(cfg), "--out", str(out), "--quiet", "--set",
                 "algo.rollouts=1000000000"])
    line = one_error_line(capsys)
    assert code == 2
    assert "memory" in line and "algo.rollouts (1000000000)" in line, line
    assert not out.exists()                # the failed run leaves no folder (nor its config)


@pytest.mark.slow
def test_the_memory_budget_can_be_set_and_is_checked(cfg, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MCEM_JAX_MEMORY", "1K")
    assert main(["run", str(cfg), "--out", str(tmp_path / "a"), "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "MCEM_JAX_MEMORY" in line and "train.seeds (2)" in line, line
    monkeypatch.setenv("MCEM_JAX_MEMORY", "lots")
    assert main(["run", str(cfg), "--out", str(tmp_path / "b"), "--quiet"]) == 2
    assert "MCEM_JAX_MEMORY must be a number" in one_error_line(capsys)
    monkeypatch.setenv("MCEM_JAX_MEMORY", "8G")
    assert resources.budget(jax.devices()[:1])[0] == 8 * 2**30
    monkeypatch.setenv("MCEM_JAX_MEMORY", "64G")
    assert main(["run", str(cfg), "--out", str(tmp_path / "c"), "--quiet"]) == 0


def test_huge_flights_are_refused(cfg, tmp_path, capsys):
    assert main(["flights", str(cfg), "--flights", "1000000000", "--steps", "100",
                 "--out", str(tmp_path / "f")]) == 2
    assert "--flights or --steps" in one_error_line(capsys)
    assert not (tmp_path / "f").exists()


@pytest.mark.slow
def test_a_long_iteration_is_announced_with_an_estimate(cfg, monkeypatch, capsys):
    run = load_runs(str(cfg), [])[0]
    monkeypatch.setattr(resources, "PROBE_STEPS", 0)
    monkeypatch.setattr(resources, "LONG_SECONDS", 0.0)
    train(run, progress=True)
    err = capsys.readouterr().err
    notice = [l for l in err.splitlines() if "environment steps" in l]
    assert len(notice) == 1, err
    # 2 seeds x (6 rollouts x 10 steps + 2 x 10 evaluation steps)
    assert "up to 160 environment steps" in notice[0], notice
    assert "lower algo.T_max (10), algo.rollouts (6), train.seeds (2)" in notice[0], notice
    monkeypatch.setattr(resources, "LONG_SECONDS", 1e9)           # short: no line
    train(run, progress=True)
    assert "environment steps" not in capsys.readouterr().err

    # --quiet hides the notice of a run under an hour, never of one of hours
    monkeypatch.setattr(resources, "LONG_SECONDS", 0.0)
    monkeypatch.setattr(resources, "steps_per_second", lambda *a, **k: 1e6)
    train(run, progress=False)
    assert "environment steps" not in capsys.readouterr().err
    monkeypatch.setattr(resources, "steps_per_second", lambda *a, **k: 1e-3)
    train(run, progress=False)
    err = capsys.readouterr().err
    assert "environment steps" in err and " h" in err or "days" in err, err


def test_an_ordinary_run_probes_nothing(cfg, monkeypatch):
    calls = []
    monkeypatch.setattr(resources, "steps_per_second", lambda *a, **k: calls.append(a) or 1.0)
    train(load_runs(str(cfg), [])[0], progress=True)
    assert calls == []


def test_the_heartbeat_speaks_only_in_long_phases():
    import time

    lines = []
    with resources.Heartbeat("[x]", after=0.3, every=0.3, write=lines.append,
                             note=" (note)") as beat:
        for k in range(5):                     # short phases: nothing
            beat.phase(f"short {k}")
            time.sleep(0.05)
        beat.phase("compiling")
        time.sleep(1.2)
    assert lines and all(l.startswith("[x]: compiling, ") and l.endswith("so far (note)")
                         for l in lines), lines
    assert 2 <= len(lines) <= 4, lines
    silent = []
    with resources.Heartbeat("[y]", enabled=False, after=0.0, write=silent.append):
        time.sleep(0.3)
    assert silent == []


@pytest.mark.parametrize("n, text", [(999, "999 B"), (1.66e12, "1.66 TB"), (2.5e7, "25 MB")])
def test_sizes_read_as_a_person_would(n, text):
    assert resources.size(n) == text


def test_sizes_name_the_fields_the_steps_grow_with_or_the_shape_holds():
    from mcem_jax.methods.em import MCEM, EMConfig

    cfg = EMConfig(rollouts=7, T_max=300, reuse=4000)
    sizes = resources.Sizes(cfg, 3, MCEM.steps)
    assert sizes.text() == "algo.T_max (300), algo.rollouts (7), train.seeds (3)"
    # an array too large names the sizes among its dimensions
    assert sizes.text((3, 4000, 300)) == "algo.reuse (4000), algo.T_max (300), train.seeds (3)"
    searching = cfg._replace(line_search="batch", ls_rollouts=20, ls_steps=5)
    assert resources.Sizes(searching, 3, MCEM.steps).text() == \
        "algo.T_max (300), algo.ls_rollouts (20), algo.ls_max (10), train.seeds (3)"
    assert MCEM.steps(searching) == 7 * 300 + 11 * 20 * 5


@pytest.mark.parametrize("sets, words", [
    (["algo.reuse=2147483647"], ["(2, 2147483647", "algo.reuse (2147483647)"]),
    (["train.seeds=2000000000"], ["train.seeds (2000000000)"]),
    (["algo.rollouts=4611686018427387904"], ["algo.rollouts must fit in 32 bits"]),
])
def test_sizes_past_any_machine_are_one_line(cfg, tmp_path, capsys, sets, words):
    args = ["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    line = one_error_line(capsys)
    assert all(w in line for w in words), line
