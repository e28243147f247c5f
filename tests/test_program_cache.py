"""The program cache (mcem_jax/training/cache.py): a second run of the same config loads the training
loop's compiled program instead of tracing and compiling it, with the same numbers; anything
that decides the program is in its key; a user's own code and unreadable entries are never
loaded."""

import jax
import numpy as np
import pytest

from mcem_jax.experiments.config import load_runs
from mcem_jax.training import cache, resources
from mcem_jax.training.loop import train, train_batch

SMALL = ["train.iterations=3", "train.seeds=2"]


def small(rollouts: int, *extra: str):
    """The default config, small. Each test compiles programs of its own sizes: the suite's
    compilation cache may already hold another test's, and a program loaded from there is not
    kept."""
    return load_runs("configs/synthetic.toml", SMALL + [f"algo.rollouts={rollouts}", *extra])[0]


@pytest.fixture
def programs(tmp_path, monkeypatch):
    """The program cache on in a folder of its own (the compilation cache on, as the command
    line has it), and a count of the update's tracings (a run that loads its program by its
    key traces nothing)."""
    cache.enable_compilation_cache()
    folder = cache.enable_program_cache(tmp_path / "programs")
    compiles = []
    real = resources.lower_checked

    def counted(jitted, args, what, lower, devices=None):
        if what.endswith("the update"):
            compiles.append(what)
        return real(jitted, args, what, lower, devices)
    monkeypatch.setattr(resources, "lower_checked", counted)
    yield folder, compiles
    cache.disable_program_cache()


def _kept(folder, suffix=".program"):
    """The keys kept (``.program``), or the executables they name (``.executable``)."""
    return sorted(p.name for p in folder.iterdir() if p.suffix == suffix)


def _same(a, b):
    for k in ("eval_return", "explore_return", "theta", "env_steps", "step_norm"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_a_second_run_loads_the_program_and_gets_the_same_numbers(programs):
    folder, compiles = programs
    run = small(11)
    first = train(run, progress=False)
    assert len(compiles) == 1 and len(_kept(folder)) == 1
    second = train(run, progress=False)
    assert len(compiles) == 1                                   # loaded, not compiled
    assert len(_kept(folder)) == 1
    _same(first, second)


def test_a_sweeps_batch_is_kept_too(programs):
    folder, compiles = programs
    runs = [small(13, f"algo.gamma={g}") for g in (0.9, 0.95)]
    first = train_batch(runs, progress=False)
    second = train_batch(runs, progress=False)
    assert len(compiles) == 1 and len(_kept(folder)) == 1
    for a, b in zip(first, second):
        _same(a, b)


def test_what_decides_the_program_is_in_its_key(programs, monkeypatch):
    """A static setting, a policy option with the same parameter count, the engine's code,
    a traced value (the key is the whole resolved config): each misses. A traced value's
    program lowers as the first's and loads its executable (a key more, no executable); then
    it loads by its own key, tracing nothing. A miss whose program XLA's compilation cache had
    and no kept executable matches (the engine's code changed) keeps nothing."""
    folder, compiles = programs
    for extra in ([], ["algo.T_max=30"], ["algo.gamma=0.9"]):
        train(small(17, *extra), progress=False)
    assert len(compiles) == 3 and len(_kept(folder)) == 3
    assert len(_kept(folder, ".executable")) == 2
    again = train(small(17, "algo.gamma=0.9"), progress=False)
    assert len(compiles) == 3
    cache.disable_program_cache()
    _same(again, train(small(17, "algo.gamma=0.9"), progress=False))
    cache.enable_program_cache(folder)
    compiles.clear()
    mlp = lambda act: load_runs({"env": {"name": "synthetic"},
                                 "policy": {"name": "mlp", "hidden": [3], "activation": act},
                                 "algo": {"name": "mcem", "rollouts": 17, "T_max": 20},
                                 "train": {"iterations": 2, "seeds": 1}})[0]
    for act in ("tanh", "relu"):
        train(mlp(act), progress=False)
    assert len(compiles) == 2 and len(_kept(folder)) == 5
    assert len(_kept(folder, ".executable")) == 4
    monkeypatch.setattr(cache, "source_digest", lambda: "another engine")
    train(small(17), progress=False)
    assert len(compiles) == 3 and len(_kept(folder)) == 5


def test_a_program_from_the_compilation_cache_is_not_kept(programs):
    """Its executable does not serialise whole: kept, the next run would load a program whose
    kernels are missing. So the next run compiles (from the compilation cache) again."""
    folder, compiles = programs
    run = small(19)
    cache.disable_program_cache()
    first = train(run, progress=False)                      # fills the compilation cache only
    cache.enable_program_cache(folder)
    second = train(run, progress=False)
    third = train(run, progress=False)
    assert len(compiles) == 3 and _kept(folder) == []
    _same(first, second)
    _same(first, third)


def test_a_users_own_environment_is_not_kept(programs):
    """``quad`` is registered by the tests (tests/helpers.py), not the engine: its module may
    change under the same name, so its programs are compiled every time."""
    folder, compiles = programs
    run = load_runs({"env": {"name": "quad"}, "algo": {"name": "mcem", "rollouts": 8,
                                                      "T_max": 20},
                     "train": {"iterations": 2, "seeds": 1}})[0]
    train(run, progress=False)
    train(run, progress=False)
    assert len(compiles) == 2 and _kept(folder) == []


def test_an_unreadable_entry_is_a_miss(programs):
    """An unreadable key: the program is traced and its executable found by its lowering.
    An unreadable executable: traced and compiled again."""
    folder, compiles = programs
    run = small(23)
    first = train(run, progress=False)
    (key,), (executable,) = folder.glob("*.program"), folder.glob("*.executable")
    key.write_bytes(b"\xff not a key")
    second = train(run, progress=False)
    assert len(compiles) == 2 and key.read_text().strip() == executable.name
    executable.write_bytes(b"not a program")
    third = train(run, progress=False)
    assert len(compiles) == 3
    key.write_text("../../elsewhere.executable")
    fourth = train(run, progress=False)
    assert len(compiles) == 4
    for res in (second, third, fourth):
        _same(first, res)


def test_a_folder_that_cannot_be_written_is_no_cache(programs, tmp_path, monkeypatch):
    """The cache's folder is under a file: nothing can be kept, and runs go on compiling."""
    folder, compiles = programs
    (tmp_path / "a file").write_text("")
    monkeypatch.setattr(cache, "_programs", tmp_path / "a file" / "programs")
    run = small(29)
    first = train(run, progress=False)
    second = train(run, progress=False)
    assert len(compiles) == 2
    _same(first, second)


def test_off_means_no_program_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("MCEM_JAX_CACHE_DIR", "off")
    assert cache.enable_program_cache() is None
    assert cache.program_path({"program": "train"}) is None
    monkeypatch.setenv("MCEM_JAX_CACHE_DIR", str(tmp_path / "c"))
    try:
        assert cache.enable_program_cache() == tmp_path / "c" / "programs"
        assert cache.program_path({"program": "train"}).parent == tmp_path / "c" / "programs"
        assert cache.program_path({"program": "train"}) != cache.program_path({"program": "x"})
    finally:
        cache.disable_program_cache()
    assert jax.process_count() == 1



def test_enable_caches_turns_on_both_or_neither(monkeypatch, tmp_path):
    """What every command and reproduction script calls: the compilation cache in the cache
    folder and the program cache in its ``programs``; with the cache off, neither, even where
    an earlier call in the process had turned the program cache on."""
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("MCEM_JAX_CACHE_DIR", str(tmp_path / "c"))
    try:
        assert cache.enable_caches() == tmp_path / "c"
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
        assert cache.program_path({"program": "train"}).parent == tmp_path / "c" / "programs"
        monkeypatch.setenv("MCEM_JAX_CACHE_DIR", "off")
        assert cache.enable_caches() is None
        assert cache.program_path({"program": "train"}) is None
    finally:
        cache.disable_program_cache()
        jax.config.update("jax_compilation_cache_dir", before)

TWO = """
[env]
name = "synthetic"
[algo]
rollouts = 12
[train]
iterations = 2
seeds = 2
[variants.power]
algo = { name = "power", H = 20, elite = 3 }
[variants.cmaes]
algo = { name = "evosax:CMA_ES", H = 20 }
"""


def test_a_fresh_process_loads_what_another_kept_and_foreign_custom_calls_are_not_kept(
        tmp_path):
    """Two commands in fresh processes: the second loads PoWER's program (XLA's own ``TopK``
    inside) and gets the same metrics; CMA-ES's (LAPACK's ``eigh``, a custom call through an
    address of the first process, which crashed a process that loaded it) is not kept."""
    import os
    import subprocess
    import sys

    cfg = tmp_path / "two.toml"
    cfg.write_text(TWO)
    env = {**os.environ, "MCEM_JAX_CACHE_DIR": str(tmp_path / "cache")}
    for out in ("a", "b"):
        done = subprocess.run([sys.executable, "-m", "mcem_jax.cli", "run", str(cfg), "--out",
                               str(tmp_path / out), "--quiet"], env=env, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-500:]
        assert len(list((tmp_path / "cache" / "programs").glob("*.program"))) == 1
    for name in ("metrics.csv",):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()


def test_variants_of_traced_values_share_an_executable_across_processes(tmp_path):
    """Fresh processes: the first runs gamma 0.9 (compiled, kept); the second gamma 0.95,
    whose program lowers alike in another process: it loads the first's executable (the
    compilation cache had it, so compiling would keep nothing) and gets the numbers of a run
    without any cache; the third loads it by gamma 0.95's own key."""
    import os
    import subprocess
    import sys

    cfg = tmp_path / "one.toml"
    cfg.write_text(TWO.split("[variants")[0])
    programs = tmp_path / "cache" / "programs"
    def run(out, gamma, cache_dir):
        env = {**os.environ, "MCEM_JAX_CACHE_DIR": cache_dir}
        done = subprocess.run([sys.executable, "-m", "mcem_jax.cli", "run", str(cfg), "--out",
                               str(tmp_path / out), "--quiet", "--set", f"algo.gamma={gamma}"],
                              env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-500:]
        return (tmp_path / out / "metrics.csv").read_text()
    run("a", 0.9, str(tmp_path / "cache"))
    b = run("b", 0.95, str(tmp_path / "cache"))
    assert len(list(programs.glob("*.program"))) == 2
    assert len(list(programs.glob("*.executable"))) == 1
    keys = {p.read_text() for p in programs.glob("*.program")}
    assert len(keys) == 1
    mtime = {p: p.stat().st_mtime_ns for p in programs.iterdir()}
    assert run("c", 0.95, str(tmp_path / "cache")) == b == run("d", 0.95, "off")
    assert {p: p.stat().st_mtime_ns for p in programs.iterdir()} == mtime   # nothing written


def test_a_program_with_lapack_inside_is_not_kept(tmp_path):
    f = jax.jit(lambda a: jax.numpy.linalg.eigh(a @ a.T)[0])
    compiled = f.lower(jax.numpy.eye(3)).compile()
    assert any("lapack" in c for c in cache.custom_calls(compiled))
    assert not cache.save_program(tmp_path / "x.executable", compiled)
    assert not (tmp_path / "x.executable").exists()
    plain = jax.jit(lambda a: a * 2).lower(jax.numpy.eye(3)).compile()
    assert cache.custom_calls(plain) == set()
    assert cache.save_program(tmp_path / "y.executable", plain)
    assert cache.load_program(tmp_path / "y.executable") is not None
