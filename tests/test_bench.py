"""scripts/bench.py's probes that reach into the engine (they patch what the training loop calls,
so a change there can leave them measuring nothing)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_the_cold_path_probe_times_the_training_loops_program(tmp_path):
    out = tmp_path / "bench"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench.py"), "--quick",
                           "--only", "coldpath", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    (row,) = json.loads(out.with_suffix(".json").read_text())["coldpath"]
    assert row["case"].startswith("configs/synthetic.toml")
    for k in ("trace_s", "lower_s", "fusion_compile_s", "classic_compile_s",
              "fusion_iteration_s", "classic_iteration_s"):
        assert row[k] > 0, k
    # the whole program, not the method's state (a small program compiles in well under 0.1 s)
    assert row["fusion_compile_s"] > 0.3
    assert row["identical"] is True
    assert "configs/synthetic.toml (the default run)" in out.with_suffix(".md").read_text()


def test_the_compile_report_counts_a_tests_compiles_and_the_script_sums_them(tmp_path,
                                                                            monkeypatch):
    """``pytest --compile-report=DIR`` (tests/conftest.py) writes a row per test with the XLA
    compile it caused; scripts/test_compiles.py sums the rows by file."""
    import jax
    import jax.numpy as jnp
    from conftest import _CompileReport

    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    import test_compiles

    report = _CompileReport(tmp_path)
    for nodeid, n in (("tests/test_a.py::test_one[x/y]", 3), ("tests/test_b.py::test_two", 0)):
        item = type("Item", (), {"nodeid": nodeid})()
        run = report.pytest_runtest_protocol(item, None)
        next(run)
        for i in range(n):     # a new program each (a shape of its own)
            jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.ones(17 + i)).block_until_ready()
        next(run, None)
    rows = test_compiles.rows_of(tmp_path)
    assert [r["test"] for r in rows] == ["tests/test_a.py::test_one[x/y]",
                                         "tests/test_b.py::test_two"]
    assert rows[0][test_compiles.COMPILE + "#n"] >= 3 and rows[0][test_compiles.COMPILE] > 0
    assert test_compiles.COMPILE not in rows[1]          # a test that compiled nothing
    table = test_compiles.summary(rows, top=1)
    assert "| test_a.py | 1 |" in table and "| test_b.py | 1 | " in table
    assert "| test_a.py::test_one[x/y] |" in table and "test_two |" not in table
    # a folder that cannot be made: one line naming the option, before any test runs
    import conftest

    (tmp_path / "a_file").write_text("")
    config = type("Config", (), {"getoption": lambda self, name: str(tmp_path / "a_file" / "r")})()
    with pytest.raises(pytest.UsageError, match=r"^--compile-report=.*a_file/r: cannot write"):
        conftest.pytest_configure(config)


def test_slow_tier_entries_mark_their_tests_and_one_that_names_none_stops_the_suite(
        monkeypatch):
    """tests/conftest.py's SLOW_TIER: an entry marks its test (a parameter may hold a "/"),
    a bare name every parametrisation; run over the whole suite, an entry that names no
    collected test is a usage error naming it, and a selection (-k, paths) is not checked."""
    from types import SimpleNamespace

    import conftest

    class Item:
        def __init__(self, nodeid):
            self.nodeid, self.marks = nodeid, []

        def add_marker(self, mark):
            self.marks.append(mark.name)

    monkeypatch.setattr(conftest, "SLOW_TIER", {"test_a.py::test_x[docs/p.md]",
                                                "test_a.py::test_y"})
    whole = SimpleNamespace(args_source=pytest.Config.ArgsSource.TESTPATHS,
                            option=SimpleNamespace(keyword=""))
    items = [Item("tests/test_a.py::test_x[docs/p.md]"), Item("tests/test_a.py::test_x[q]"),
             Item("tests/test_a.py::test_y[1]"), Item("tests/test_a.py::test_y[2]")]
    conftest.pytest_collection_modifyitems(whole, items)
    assert [i.marks for i in items] == [["slow"], [], ["slow"], ["slow"]]
    with pytest.raises(pytest.UsageError,
                       match=r"SLOW_TIER names no test: \['test_a.py::test_y'\]"):
        conftest.pytest_collection_modifyitems(whole, items[:2])
    picked = SimpleNamespace(args_source=pytest.Config.ArgsSource.ARGS,
                             option=SimpleNamespace(keyword=""))
    conftest.pytest_collection_modifyitems(picked, items[:2])          # a selection: no error
    keyword = SimpleNamespace(args_source=pytest.Config.ArgsSource.TESTPATHS,
                              option=SimpleNamespace(keyword="test_x"))
    conftest.pytest_collection_modifyitems(keyword, items[:2])
