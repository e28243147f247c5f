"""A user's own environment, policy and method, from a folder outside the repository, through
the command line (run, sweep, landscape) and the Python API; and every bad name, path, type or
range is one line with exit code 2."""

import csv
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from mcem_jax import (ConfigError, EMHParams, PoWERConfig, PoWERHParams, get_policy, load_runs,
                      make_run, train)
from mcem_jax.cli import main
from mcem_jax.experiments.sweep import export, sweep_runs

HERE = Path(__file__).resolve().parent / "user_problem"

CONFIG = """
title = "a point mass of my own"
[env]
name = "point_mass:ENV"
target = 1.0
[algo]
name = "power"
rollouts = 10
H = 30
sigma = 0.5
[train]
iterations = 3
seeds = 2
eval_rollouts = 2
eval_steps = 30
"""


@pytest.fixture
def user_folder(tmp_path, monkeypatch):
    """The user's folder (their modules and config), and another working directory."""
    folder = tmp_path / "my_project"
    folder.mkdir()
    for name in ("point_mass.py", "random_search.py"):
        shutil.copy(HERE / name, folder / name)
    (folder / "my.toml").write_text(CONFIG)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return folder


def rows(path):
    return list(csv.DictReader(path.open()))


@pytest.mark.slow
def test_a_users_environment_runs_sweeps_and_draws_a_landscape_from_any_folder(user_folder,
                                                                                 capsys):
    cfg = str(user_folder / "my.toml")
    assert main(["run", cfg, "--out", "r", "--quiet"]) == 0
    got = rows(Path("r/metrics.csv"))
    assert len(got) == 2 * 4 and {r["variant"] for r in got} == {"main"}
    assert np.isfinite([float(r["eval_return"]) for r in got]).all()

    # a grid over one of the user's own parameters: one compiled program
    assert main(["sweep", cfg, "--grid", "env.target=0.5,1.0,1.5", "--out", "s", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "3 points" in text and "1 compiled program(s)" in text
    points = rows(Path("s/points.csv"))
    assert [float(p["env.target"]) for p in points] == [0.5, 1.0, 1.5]
    assert len({p["final_return_mean"] for p in points}) == 3

    land = user_folder / "land.toml"
    land.write_text(CONFIG + "[landscape]\nparams = [0, 1]\nx = [-2.0, 2.0]\ny = [-2.0, 2.0]\n"
                    "grid = [5, 4]\nrollouts = 2\nstarts = [[0.0, 0.0, 0.0]]\n")
    assert main(["landscape", str(land), "--out", "l", "--quiet"]) == 0
    assert np.load("l/landscape.npz")["J_main"].shape == (5, 4)


def user_module(folder, name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"user_{name}", folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_the_same_experiment_from_python_objects(user_folder):
    ENV = user_module(user_folder, "point_mass").ENV
    policy = get_policy(ENV)
    params = ENV.make_params(target=1.0)
    run = make_run(ENV, policy, PoWERConfig(rollouts=10, H=30), PoWERHParams(0.5, params),
                   iterations=3, seeds=2, eval_rollouts=2, eval_steps=30)
    from_python = train(run, progress=False)
    from_config = train(load_runs(user_folder / "my.toml")[0], progress=False)
    np.testing.assert_allclose(from_python["theta"], from_config["theta"], rtol=1e-6)
    np.testing.assert_allclose(from_python["eval_return"], from_config["eval_return"], rtol=1e-6)

    # the sweep from objects: two targets, one program, stored and exported
    pairs = [({"env.target": t}, make_run(ENV, policy, PoWERConfig(rollouts=10, H=30),
                                          PoWERHParams(0.5, ENV.make_params(target=t)),
                                          iterations=2, seeds=2, eval_rollouts=2, eval_steps=30))
             for t in (0.5, 1.5)]
    result = sweep_runs(pairs, out=user_folder / "sw", name="mine", progress=False,
                        log=lambda line: None)
    assert result.trained == 2 and result.programs == 1
    assert "points.csv" in export(result, log=lambda line: None)
    again = sweep_runs(pairs, out=user_folder / "sw", name="mine", progress=False,
                       log=lambda line: None)
    assert again.trained == 0 and len(again.points()) == 2


@pytest.mark.slow
def test_a_method_added_in_one_file_runs_from_a_config_and_in_a_sweep(user_folder, capsys):
    cfg = user_folder / "rs.toml"
    cfg.write_text(CONFIG.replace('name = "power"', 'name = "random_search:METHOD"')
                   .replace("H = 30\nsigma = 0.5", "H = 30\nsigma = 0.3"))
    assert main(["run", str(cfg), "--out", "rs", "--quiet"]) == 0
    got = rows(Path("rs/metrics.csv"))
    assert int(got[-1]["rollouts"]) == 3 * 11
    first = np.array([float(r["eval_return"]) for r in got if r["iteration"] == "0"])
    last = np.array([float(r["eval_return"]) for r in got if r["iteration"] == "3"])
    assert np.all(last >= first - 1e-6)   # random search never accepts a worse evaluation
    assert main(["sweep", str(cfg), "--grid", "algo.sigma=0.1,0.3", "--out", "rss",
                 "--quiet"]) == 0
    assert "1 compiled program(s)" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="unknown key 'algo.gamam'.*known: \\['H', 'name', 'rollouts', 'sigma'\\]"):
        load_runs(cfg, ["algo.gamam=0.5"])
    # gamma is MCEM's: accepted at MCEM's default (one config can hold both), refused otherwise
    assert load_runs(cfg, ["algo.gamma=0.95"])[0].method.name == "random_search"
    with pytest.raises(ConfigError, match="algo.gamma does not apply"):
        load_runs(cfg, ["algo.gamma=0.5"])


@pytest.mark.parametrize("sets, field", [
    (['env.name="no_such_module:ENV"'], "env.name.*cannot import module 'no_such_module'"),
    (['env.name="point_mass:NOPE"'], "env.name.*has no attribute 'NOPE'"),
    (['env.name="point_mass:NOT_AN_ENV"'], "env.name.*int, not a mcem_jax.envs.Env"),
    (['env.name="point_mass"'], "env.name must be one of"),
    (["env.targte=2.0"], "unknown key 'env.targte'.*did you mean 'target'"),
    (["env.noise=-1.0"], "env.noise must be >= 0"),
    (["env.noise=nan"], "env.noise must be a finite number"),
    (['env.backend="mjx"'], "env.backend applies to brax"),
    (['policy.name="point_mass:gain_policy"', "policy.scael=2.0"], "policy.scael"),
    (['policy.name="point_mass:ENV"'], "policy.name.*is a Env, not a Policy"),
    (['policy.name="quadratic"'], "policy.name must be"),
    (['policy.name="linear"', "policy.clip=[1, 2]"], "policy"),
    (['policy.name="point_mass:wrong_size"'], "policy.name: .*cannot act on .*size 3"),
    (['algo.name="no_such_module:M"'], "algo.name.*cannot import"),
    (['algo.name="point_mass:ENV"'], "algo.name.*not a mcem_jax.Method"),
    (['algo.name="ppo"'], "algo.name must be one of"),
    (["algo.H=0"], "algo.H must be >= 1"),
    (["algo.sigma=nan"], "algo.sigma must be finite"),
    (["algo.sigma=[1, 2]"], "algo.sigma must be a number or a list of 3 numbers"),
    (["train.seed=99999999999999999999"], "train.seed"),
])
def test_bad_names_paths_types_and_ranges_are_one_line_and_exit_2(user_folder, capsys, sets,
                                                                   field):
    argv = ["run", str(user_folder / "my.toml"), "--out", "x", "--quiet"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mcem-jax: error: "), err
    import re
    assert re.search(field, err[0]), err[0]


def test_policies_by_family_with_options_and_the_environment_default(user_folder):
    runs = load_runs(user_folder / "my.toml", ['policy.name="linear"', "policy.clip=0.5"])
    p = runs[0].policy
    assert p.n_params == 3
    assert float(p.apply(np.array([10.0, 0.0, 0.0]), np.ones(3))[0]) == 0.5
    gain = load_runs(user_folder / "my.toml", ['policy.name="point_mass:gain_policy"',
                                               "policy.scale=2.0"])[0]
    assert gain.resolved["policy"]["scale"] == 2.0
    assert float(gain.policy.apply(np.ones(3), np.ones(3))[0]) == 6.0


# ---------------------------------------------------------------------------------------------
# The Python API validates like the config

@pytest.mark.parametrize("build, field", [
    (lambda: EMHParams(gamma=0.99, delta=0.95, sigma=1.0, env=None), "algo.gamma = 0.99 must be <"),
    (lambda: EMHParams(gamma=0.5, delta=1.5, sigma=1.0, env=None), "algo.delta must be in"),
    (lambda: EMHParams(gamma=0.5, delta=0.9, sigma=0.0, env=None), "algo.sigma must be >"),
    (lambda: EMHParams(gamma=float("nan"), delta=0.9, sigma=1.0, env=None), "algo.gamma must be a finite"),
    (lambda: EMHParams(0.5, 0.9, [1.0, float("inf")], None), "algo.sigma must be a finite"),
    (lambda: PoWERHParams(sigma=-1.0, env=None), "algo.sigma must be >"),
    (lambda: EMHParams(0.5, 0.9, 1.0, None, sigma_band=(2.0, 3.0)), "algo.sigma_band"),
])
def test_hyperparameters_built_from_concrete_values_are_checked(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_inside_jit_and_vmap_nothing_is_checked():
    from mcem_jax.methods.baselines.cem import CEMHParams
    from mcem_jax.methods.baselines.gradients import PGHParams

    good = EMHParams(0.9, 0.99, np.ones(2), None)
    # tracing rebuilds the pytree with tracers and placeholders: no check, no error
    assert jax.jit(lambda hp: hp.gamma * 2)(good) == 1.8
    stacked = EMHParams(np.array([0.9, 0.8]), np.array([0.99, 0.95]), np.ones((2, 2)), None)
    assert jax.vmap(lambda hp: hp.gamma / hp.delta)(stacked).shape == (2,)
    assert jax.tree.map(lambda x: -1.0, good).gamma == -1.0
    # the other methods' types check too
    for build in (lambda: PGHParams(lr=float("inf"), sigma=1.0, env=None),
                  lambda: PGHParams(lr=0.1, sigma=1.0, env=None, max_norm=float("nan")),
                  lambda: CEMHParams(sigma=1.0, env=None, noise=float("nan"))):
        with pytest.raises(ValueError, match="algo"):
            build()
    assert PGHParams(lr=0.1, sigma=1.0, env=None).max_norm == np.inf   # inf: documented


def test_power_needs_no_gamma_and_counts_its_horizon_in_H(user_folder):
    from mcem_jax import make_em

    ENV = user_module(user_folder, "point_mass").ENV

    alg = make_em(ENV, get_policy(ENV), PoWERConfig(rollouts=5, H=12))
    state, metrics = jax.jit(alg.update)(alg.init(np.zeros(3)), jax.random.key(0),
                                         PoWERHParams(np.full(3, 0.5), ENV.make_params()))
    assert int(metrics.env_steps) == 5 * 12 and int(metrics.rollouts) == 5
    assert not bool(metrics.no_reward) and not bool(metrics.negative_reward)


@pytest.mark.slow
def test_brax_inverted_pendulum_trains_from_a_config(tmp_path):
    """A brax environment by name (sizes read from brax); a smoke run of its config."""
    cfg = Path(__file__).resolve().parents[1] / "configs" / "brax_inverted_pendulum.toml"
    run = load_runs(cfg, ["train.iterations=1", "train.seeds=1", "algo.rollouts=4",
                          "algo.H=20", "train.eval_steps=20", "train.eval_rollouts=1"])[0]
    assert (run.env.name, run.env.obs_size, run.env.action_size) == ("brax:inverted_pendulum",
                                                                      4, 1)
    res = train(run, progress=False)
    assert res["eval_return"].shape == (1, 2) and np.all(res["eval_return"] >= 1)
    assert np.all(np.isfinite(res["theta"])) and not np.allclose(res["theta"][0, 1], 0.0)
    with pytest.raises(ConfigError, match="brax has no environment 'nope'"):
        load_runs({"env": {"name": "brax:nope"}})
    with pytest.raises(ConfigError, match="env.backend must be one of"):
        load_runs({"env": {"name": "brax:inverted_pendulum", "backend": "warp"}})


@pytest.mark.slow
def test_the_own_problem_page_s_python_snippet_runs_as_written(tmp_path):
    """docs/own_problem.md: point.py and the Python snippet, copied from the page, run from the
    folder that holds my_project/ (the snippet puts it on sys.path itself)."""
    import re
    import subprocess
    import sys

    page = (Path(__file__).parents[1] / "docs" / "own_problem.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", page, re.S)
    (tmp_path / "my_project").mkdir()
    (tmp_path / "my_project" / "point.py").write_text(blocks[0])
    snippet = next(b for b in blocks if "sys.path.insert" in b)
    done = subprocess.run([sys.executable, "-c", snippet], cwd=tmp_path, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "sw" / "points.csv").is_file()
