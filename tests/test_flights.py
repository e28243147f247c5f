"""Flights outside JAX (mcem_jax/training/flights.py): the same numbers on every backend with
the same simulator, a killed Ray actor and a lost cluster, a user's simulator by import path
(tests/sims.py), EnvPool's ports, and bad ``[flights]`` keys as one line."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcem_jax import train
from mcem_jax.cli import main
from mcem_jax.experiments.config import load_runs
from mcem_jax.training.flights import estimate, shares

HERE = Path(__file__).resolve().parent
CART = """
[env]
name = "external:sims:Cart"
[algo]
name = "power"
rollouts = 8
H = 100
[train]
iterations = 2
seeds = 2
eval_rollouts = 3
eval_steps = 100
"""
SAME = ("theta", "eval_return", "env_steps", "rollouts")


def trained(raw: str, sets=(), tmp_path=None):
    return train(load_runs(_toml(raw, tmp_path), list(sets))[0], progress=False)


def _toml(raw: str, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(raw)
    return path


def assert_same(a, b):
    for key in SAME:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@given(m=st.integers(1, 300), W=st.integers(1, 40))
@settings(max_examples=60, deadline=None)
def test_shares_are_contiguous_and_nearly_equal(m, W):
    got = shares(m, W)
    assert got[0][0] == 0 and got[-1][1] == m and len(got) == min(m, W)
    assert all(b == c for (_, b), (c, _) in zip(got, got[1:]))
    sizes = [b - a for a, b in got]
    assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1


@pytest.mark.parametrize("name,return_exp", [("gymnasium:CartPole-v1", 0.0),
                                             ("external:sims:Cart", 0.0),
                                             ("external:sims:Cart", 2.0)])
def test_rows_flown_apart_are_the_batchs_rows(name, return_exp):
    """What a Ray actor flies: rows ``a:b`` with seed ``seed + a`` are rows ``a:b`` of the
    batch (per-step parameters, random horizons), and the shares finished together (the
    episodic transform reads the whole batch) are the batch's, bit for bit."""
    import jax

    from mcem_jax.envs.gymnasium_adapter import GymParams
    from mcem_jax.experiments.registry import get_env, get_policy
    from mcem_jax.training.driver import ExternalFlyer

    env = get_env(name)
    ext, policy = env.external, get_policy(env, "linear")
    act = ExternalFlyer.acting(policy)(None)
    rng = np.random.default_rng(2)
    m, T = 7, 80
    params = rng.normal(size=(m, T, policy.n_params)).astype(np.float32)
    horizons = rng.integers(10, T, m)
    hp = GymParams(return_exp=return_exp)
    try:
        whole = ext.fly(act, params, horizons, T, 11, hp)
        parts = [ext.fly_rows(act, params[a:b], horizons[a:b], T, 11 + a, hp)
                 for a, b in shares(m, 3)]
        apart = ext.finish(tuple(np.concatenate([p[k] for p in parts]) for k in range(4)), hp)
        for x, y in zip(whole, apart):
            np.testing.assert_array_equal(x, y)
    finally:
        ext.close()
    del jax


def test_a_users_simulator_flies_by_import_path_on_one_or_two_processes(tmp_path):
    """``external:sims:Cart`` (a gymnasium.Env in plain Python beside the config) learns
    through ask/tell; two worker processes fly its numbers."""
    one = trained(CART, (), tmp_path)
    two = trained(CART, ["flights.workers=2"], tmp_path)
    assert_same(one, two)
    assert np.all(np.isfinite(one["eval_return"]))
    assert np.any(one["theta"][:, -1] != one["theta"][:, 0])


def test_a_registered_simulator_flies_the_external_ones_numbers(tmp_path):
    """docs/own_problem.md's other way: the class registered with gymnasium at import
    (``gymnasium:sims:Cart-v0``), here on two worker processes that import ``sims``
    themselves."""
    raw = CART.replace("external:sims:Cart", "gymnasium:sims:Cart-v0")
    assert_same(trained(CART, (), tmp_path), trained(raw, ["flights.workers=2"], tmp_path))


def test_envpools_threads_change_no_number(tmp_path):
    raw = CART.replace("external:sims:Cart", "envpool:CartPole-v1")
    assert_same(trained(raw, (), tmp_path), trained(raw, ["flights.workers=2"], tmp_path))


def _line(capsys, args, tmp_path) -> str:
    sets = [x for a in args for x in ("--set", a)]
    code = main(["run", str(_toml(CART, tmp_path)), "--out", str(tmp_path / "o"), "--quiet",
                 *sets])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert not (tmp_path / "o").exists()
    return err[0]


@pytest.mark.parametrize("sets,says", [
    (["flights.backend=\"slurm\""], "flights.backend must be one of ['local', 'ray']"),
    (["flights.workers=0"], "flights.workers must be an integer in 1..4096"),
    (["flights.workers=5000"], "flights.workers must be an integer in 1..4096"),
    (["flights.workers=1.5"], "flights.workers"),
    (["flights.address=\"auto\""], "flights.address is a Ray cluster's"),
    (["flights.backend=\"ray\"", "flights.address=\"nonsense\""],
     "flights.address must be 'auto' or 'HOST:PORT'"),
    (["flights.backend=\"ray\"", "flights.address=\"127.0.0.1:1\""],
     "flights.address = '127.0.0.1:1': no Ray cluster answers there"),
    (["env.workers=2", "flights.workers=3"], "env.workers = 2 and flights.workers = 3"),
    (["flights.color=1"], "unknown key 'flights.color'"),
    (["env.name=\"external:sims:Nope\""], "module 'sims' has no attribute 'Nope'"),
    (["env.name=\"external:no_such_module_here:make\""],
     "cannot import module 'no_such_module_here'"),
    (["env.name=\"external:sims:np\""], "calling it failed"),
    (["env.name=\"synthetic\"", "flights.workers=2"], "[flights] applies to environments "
                                                       "flown outside JAX"),
    (["env.name=\"envpool:NoSuchTask-v0\""], "EnvPool has no such task"),
])
def test_bad_flights_are_one_line_naming_the_key(sets, says, tmp_path, capsys):
    line = _line(capsys, sets, tmp_path)
    assert says in line, line


def test_ray_not_installed_says_the_install_command(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)         # import ray raises ImportError
    line = _line(capsys, ["flights.backend=\"ray\""], tmp_path)
    assert "flights.backend = 'ray' needs ray: pip install -e '.[ray]'" in line


# --- Ray: each test's process starts its own local head (ray.init in flights.connect) -------

@pytest.fixture
def one_cluster_at_a_time():
    """Ray's tests take turns (two heads starting at once on 2 busy cores time out): one
    pytest-xdist worker runs them all (``xdist_group``, with ``--dist loadgroup`` in
    pyproject.toml's addopts), and this lock holds where they are spread otherwise."""
    import fcntl
    import tempfile

    with open(Path(tempfile.gettempdir()) / "mcem-jax-ray-tests.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


@pytest.fixture
def ray_here(one_cluster_at_a_time):
    ray = pytest.importorskip("ray")
    yield ray
    ray.shutdown()


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
@pytest.mark.parametrize("name,sets", [
    ("gymnasium:CartPole-v1", []),
    ("gymnasium:Swimmer-v5", ["algo.H=60", "train.eval_steps=60", "env.return_exp=10.0"]),
    ("envpool:Swimmer-v5", ["algo.H=60", "train.eval_steps=60", "env.return_exp=10.0"]),
    ("external:sims:Cart", ["algo.name=\"mcem\"", "algo.T_max=100", "algo.line_search=\"batch\""]),
])
def test_every_backend_flies_the_same_numbers(name, sets, ray_here, tmp_path):
    """One process, two worker processes (EnvPool: two threads) and two Ray actors give the
    same metrics, bit for bit (MCEM's line search's points flown on the actors too)."""
    raw = CART.replace("external:sims:Cart", name)
    one = trained(raw, sets, tmp_path)
    for more in (["flights.workers=2"], ["flights.backend=\"ray\"", "flights.workers=2"]):
        assert_same(one, trained(raw, sets + more, tmp_path))


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_a_killed_actor_is_restarted_and_changes_no_number(ray_here, tmp_path, monkeypatch):
    """The simulator's process dies (SIGKILL) in the middle of a plan: Ray restarts the actor,
    its share is flown again, and every number is the uninterrupted run's."""
    marker = tmp_path / "crash-once"
    marker.write_text("")
    monkeypatch.setenv("MCEM_JAX_TEST_CRASH", str(marker))   # the actors inherit it
    raw = CART.replace("external:sims:Cart", "external:sims:crashing")
    got = trained(raw, ["flights.backend=\"ray\"", "flights.workers=2"], tmp_path)
    assert not marker.exists()                                 # it did die
    one = trained(raw, [], tmp_path)                           # the marker is gone: no crash
    assert_same(one, got)


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_a_cluster_that_goes_away_is_one_line_and_the_rerun_resumes(tmp_path,
                                                                    one_cluster_at_a_time):
    """A cluster stopped under a training (``ray stop --force``): one error line and exit 2,
    the checkpoints kept; the rerun on this machine resumes from the last one and ends where
    an uninterrupted run ends."""
    pytest.importorskip("ray")
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get(
        "PYTHONPATH", "")]), RAY_USAGE_STATS_ENABLED="0")
    port = "6391"
    cfg = _toml(CART.replace("iterations = 2", "iterations = 150")
                + "checkpoint_every = 0.2\n", tmp_path)
    out = tmp_path / "o"
    ray_cli = [str(bin_dir / "ray")]
    subprocess.run(ray_cli + ["start", "--head", f"--port={port}", "--num-cpus=2",
                              "--include-dashboard=false", "--disable-usage-stats"],
                   env=env, check=True, capture_output=True, timeout=120)
    try:
        proc = subprocess.Popen([str(bin_dir / "mcem-jax"), "run", str(cfg), "--out", str(out),
                                 "--quiet", "--set", "flights.backend=\"ray\"", "--set",
                                 "flights.workers=2", "--set",
                                 f"flights.address=\"127.0.0.1:{port}\""],
                                env=env, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 120
        while time.time() < deadline and len(list((out / "checkpoints").glob("*.npz"))) < 2:
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read()
    finally:
        subprocess.run(ray_cli + ["stop", "--force"], env=env, capture_output=True,
                       timeout=120)
    err = proc.communicate(timeout=180)[1]
    mine = [line for line in err.splitlines() if line.startswith("mcem-jax:")]
    assert proc.returncode == 2, err[-2000:]
    assert len(mine) == 1 and "flights.backend = 'ray': the cluster failed the flights; " \
        "rerun the command to resume from the last checkpoint" in mine[0], mine
    assert list((out / "checkpoints").glob("*.npz"))
    again = subprocess.run([str(bin_dir / "mcem-jax"), "run", str(cfg), "--out", str(out),
                            "--quiet"], env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "resuming from iteration" in again.stderr, again.stderr
    whole = tmp_path / "whole"
    subprocess.run([str(bin_dir / "mcem-jax"), "run", str(cfg), "--out", str(whole), "--quiet"],
                   env=env, check=True, capture_output=True, timeout=600)
    assert (out / "metrics.csv").read_bytes() == (whole / "metrics.csv").read_bytes()


def test_the_estimate_is_the_plans_steps_over_its_share_and_the_round_trip():
    assert estimate(1000.0, 16, 1000, 0.0, 16) == pytest.approx(16000.0)
    assert estimate(1000.0, 16, 1000, 1.0, 16) == pytest.approx(8000.0)
    assert estimate(1000.0, 64, 1000, 0.0, 64) == pytest.approx(64000.0)
    assert estimate(1000.0, 16, 1000, 0.0, 64) == pytest.approx(16000.0)   # 16 rows, 16 busy
