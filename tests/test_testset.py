"""Test sets (mcem_jax/experiments/testset.py, `mcem-jax test RUN --models FILE`) and tables of models
drawn per rollout (env.randomize.models): each model's score is that model's, every
controller and model flies the same keys, the three file forms give one table, the outputs
are whole and never overwritten unasked, and every bad file is one line with exit code 2."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.cli import main
from mcem_jax.core.randomize import RandomizeError, kinds, models, read_models
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.experiments.evaluation import flights
from mcem_jax.experiments.export import read_run
from mcem_jax.experiments.testset import fly_controllers, fly_run

# one worker runs this file's tests (--dist loadgroup), so the module's trained run
# (:func:`learned`) is trained once, not once per pytest-xdist worker
pytestmark = pytest.mark.xdist_group("testset")

TARGET = '''"""A 1-D target: act a = theta, earn exp(-(a - target + noise N(0,1))^2) a
step; fall when |a - target| > limit."""
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcem_jax import Env
from mcem_jax.envs import ParamError
from mcem_jax.core.policies import linear


class TargetParams(NamedTuple):
    target: float = 0.0
    limit: float = 1.0
    noise: float = 0.0
    steps: int = 1


def step(s, a, key, p):
    e = jnp.reshape(a, ()) - p.target + p.noise * jax.random.normal(key, ())
    return s + 1, jnp.ones(1), jnp.exp(-e ** 2)[None], jnp.abs(e) > p.limit


def check(p):
    if not p.limit > 0:
        raise ParamError(f"env.limit must be > 0, got {p.limit}")
    if not p.noise >= 0:
        raise ParamError(f"env.noise must be >= 0, got {p.noise}")


ENV = Env(name="target", reset=lambda k, p: (jnp.zeros(()), jnp.ones(1)), step=step,
          params_type=TargetParams, obs_size=1, action_size=1, check_params=check,
          policy=lambda env: linear(1))
'''

CONFIG = """
[env]
name = "target_env:ENV"
[policy]
theta0 = [0.3]
[algo]
name = "mcem"
rollouts = 6
T_max = 5
sigma = 0.2
[train]
iterations = 2
seeds = 2
eval_rollouts = 2
eval_steps = 5
"""


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """A finished run of two variants (two seeds each) of the target problem."""
    folder = tmp_path_factory.mktemp("target")
    (folder / "target_env.py").write_text(TARGET)
    (folder / "run.toml").write_text(CONFIG + "[variants.a]\n[variants.b]\n"
                                     "policy.theta0 = [-0.4]\n")
    assert main(["run", str(folder / "run.toml"), "--out", str(folder / "out"), "--quiet"]) == 0
    return folder


def test_each_models_score_is_that_models_and_falls_are_counted(learned):
    table = {"target": np.array([-1.5, -0.5, 0.0, 0.5, 1.5])}
    tested = fly_run(learned / "out", table, episodes=3, steps=7)
    (run_a, thetas_a), _ = read_run(learned / "out")
    a = tested[0]
    assert a.score.shape == (2, 5, 3) and list(a.seeds) == sorted(thetas_a)
    for s, seed in enumerate(a.seeds):
        theta = float(thetas_a[seed][0])
        for k, target in enumerate(table["target"]):
            fell = abs(theta - target) > 1.0
            assert bool(a.crashed[s, k].all()) == fell and bool(a.crashed[s, k].any()) == fell
            # a fall ends the first step
            want = np.exp(-(theta - target) ** 2) * (1 if fell else 7)
            np.testing.assert_allclose(a.score[s, k], want, rtol=1e-5)
    summary = a.summary()
    assert summary["crashes"] == int(a.crashed.sum()) and summary["flights"] == 2 * 5 * 3
    worst = int(np.argmin(a.score.mean(axis=(0, 2))))
    assert summary["worst_model"]["model"] == worst
    assert summary["worst_model"]["target"] == table["target"][worst]
    rows = a.rows()
    assert len(rows) == 10 and {r["crashes"] for r in rows} <= {0, 3}


def test_every_controller_and_model_flies_the_same_keys_as_one_flights_call(learned):
    run, thetas = read_run(learned / "out")[1]
    table = {"target": np.array([0.0, 0.2]), "noise": np.array([0.05, 0.1])}
    got = fly_controllers(run, thetas, table, episodes=4, steps=6, seed=7)
    for s, seed in enumerate(got.seeds):
        for k in range(2):
            params = run.hparams.env._replace(target=jnp.float32(table["target"][k]),
                                              noise=jnp.float32(table["noise"][k]))
            one = flights(run.env, run.policy, jnp.asarray(thetas[seed], jnp.float32),
                          jax.random.key(7), params, n=4, T=6)
            np.testing.assert_allclose(got.score[s, k], np.asarray(one.score), rtol=1e-5)
    again = fly_controllers(run, thetas, table, episodes=4, steps=6, seed=7)
    np.testing.assert_array_equal(again.score, got.score)                # seeded: the same
    other = fly_controllers(run, thetas, table, episodes=4, steps=6, seed=8)
    assert not np.array_equal(other.score, got.score)


def test_csv_models_and_grid_files_give_one_table(learned, tmp_path):
    run = read_run(learned / "out")[0][0]
    (tmp_path / "m.csv").write_text("# two targets, two limits\ntarget,limit\n"
                                    "0.0,0.5\n0.0,2.0\n1.0,0.5\n1.0,2.0\n")
    (tmp_path / "m.toml").write_text("[models]\ntarget = [0.0, 0.0, 1.0, 1.0]\n"
                                     "limit = [0.5, 2.0, 0.5, 2.0]\n")
    (tmp_path / "g.toml").write_text("[grid]\ntarget = [0.0, 1.0]\nlimit = [0.5, 2.0]\n")
    tables = [read_models(tmp_path / f, run.env, run.hparams.env)
              for f in ("m.csv", "m.toml", "g.toml")]
    for t in tables[1:]:
        assert list(t) == ["target", "limit"]
        for name in t:
            np.testing.assert_array_equal(t[name], tables[0][name])


def test_the_command_writes_the_table_and_picture_and_never_overwrites(learned, capsys):
    models = learned / "winds.toml"
    models.write_text("[grid]\ntarget = [-1.5, 0.0, 1.5]\nnoise = [0.0, 0.1]\n")
    out = learned / "out" / "test-winds"
    assert main(["test", str(learned / "out"), "--models", str(models), "--episodes", "2"]) == 0
    printed = capsys.readouterr().out
    assert "worst model" in printed and f"wrote {out}" in printed
    lines = (out / "test.csv").read_text().splitlines()
    assert lines[0].startswith("variant,label,seed,model,target,noise,episodes,mean,sd,worst")
    assert len(lines) == 1 + 2 * 2 * 6                      # variants x seeds x models
    report = json.loads((out / "test.json").read_text())
    assert [v["variant"] for v in report["variants"]] == ["a", "b"]
    assert all(len(v["per_model"]) == 6 for v in report["variants"])
    assert (out / "test.png").stat().st_size > 1000
    before = (out / "test.csv").read_bytes()
    assert main(["test", str(learned / "out"), "--models", str(models)]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert (out / "test.csv").read_bytes() == before
    assert main(["test", str(learned / "out"), "--models", str(models), "--episodes", "1",
                 "--overwrite"]) == 0
    assert (out / "test.csv").read_bytes() != before


@pytest.mark.parametrize("name, text, message", [
    ("m.csv", "target,limt\n0,1\n", "has no parameter 'limt'"),
    ("m.csv", "target\n0\nnan\n", "model row 2, target: not a finite number"),
    ("m.csv", "target,limit\n0,1\n0\n", "model row 2 has 1 values, the header 2"),
    ("m.csv", "target\n", "a header of parameter names and at least one model"),
    ("m.csv", "target,limit\n0,-1\n", "model 0 ({'target': 0.0, 'limit': -1.0}) is outside"),
    ("m.csv", "steps\n1.5\n", "'steps' is an integer or boolean parameter"),
    ("m.toml", "[models]\ntarget = [0.0, 1.0]\nlimit = [1.0]\n", "must be of one length"),
    ("m.toml", "[grid]\ntarget = []\n", "grid.target must be a non-empty list"),
    ("m.toml", "[grid\n", "not valid TOML"),
    ("m.txt", "target\n0\n", "a .csv or a .toml file"),
])
def test_bad_model_files_are_one_line_and_exit_2(learned, tmp_path, capsys, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    assert main(["test", str(learned / "out"), "--models", str(path),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(path) in err[0]
    assert not (tmp_path / "o").exists()                    # refused before writing anything


def test_a_missing_file_run_or_option_is_one_line(learned, tmp_path, capsys):
    for argv, message in (
            (["test", str(learned / "out"), "--models", str(tmp_path / "none.csv")],
             "no such file"),
            (["test", str(tmp_path), "--models", str(tmp_path / "none.csv")],
             "no config.toml there"),
            (["test", str(learned / "out"), "--models", "x.csv", "--episodes", "0"],
             "--episodes must be in 1.."),
            (["test", str(learned / "out")], "the following arguments are required: --models")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]


# ---------------------------------------------------------------------------------------------
# env.randomize.models: a row of a table per rollout


def test_a_table_of_models_is_drawn_a_row_per_rollout_beside_the_config(learned, tmp_path,
                                                                         monkeypatch):
    (learned / "train.csv").write_text("target,noise\n-0.5,0.0\n0.25,0.1\n0.5,0.2\n")
    cfg = learned / "rows.toml"
    cfg.write_text(CONFIG.replace("[policy]", '[env.randomize]\nmodels = "train.csv"\n'
                                  'limit = { uniform = [1.0, 2.0] }\n[policy]'))
    monkeypatch.chdir(tmp_path)                              # the file is found beside the config
    run = load_runs(cfg)[0]
    assert kinds(run.hparams.env) == (("limit", "uniform"), ("noise", "rows 3"),
                                      ("target", "rows 3"))
    drawn = models(jax.random.split(jax.random.key(0), 300), run.hparams.env)
    pairs = set(zip(np.asarray(drawn.target).tolist(),
                    np.round(np.asarray(drawn.noise, np.float64), 6).tolist()))
    assert pairs == {(-0.5, 0.0), (0.25, 0.1), (0.5, 0.2)}          # rows, their fields together
    again = models(jax.random.split(jax.random.key(0), 300), run.hparams.env)
    np.testing.assert_array_equal(np.asarray(again.target), np.asarray(drawn.target))
    # the resolved config carries the rows themselves: config.toml reloads without the file
    table = run.resolved["env"]["randomize"]["models"]
    assert table == {"target": [-0.5, 0.25, 0.5], "noise": [0.0, 0.1, 0.2]}
    reloaded = load_runs({**run.resolved, "env": dict(run.resolved["env"])})[0]
    assert kinds(reloaded.hparams.env) == kinds(run.hparams.env)
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 0


def test_a_parameter_in_the_table_and_a_distribution_is_refused(learned):
    (learned / "both.csv").write_text("target\n0.0\n")
    (learned / "both.toml").write_text(CONFIG.replace(
        "[policy]", '[env.randomize]\nmodels = "both.csv"\ntarget = { uniform = [0.0, 1.0] }\n'
        "[policy]"))
    with pytest.raises(ConfigError, match="drawn both from a distribution and from"):
        load_runs(learned / "both.toml")
    run = read_run(learned / "out")[0][0]
    with pytest.raises(RandomizeError, match="no parameter 'nope'"):
        read_models({"nope": [1.0]}, run.env, run.hparams.env)


def test_another_environment_flies_the_same_controllers(learned, capsys):
    import sys

    sys.path.insert(0, str(learned))
    import target_env

    target_env.SHIFTED = dataclasses.replace(target_env.ENV, name="shifted", step=lambda s, a, k, p:
                                             target_env.step(s, a, k, p._replace(
                                                 target=p.target + 0.5)))
    table = {"target": np.array([-0.5, 0.0])}
    moved = fly_run(learned / "out", table, episodes=2, steps=4, env="target_env:SHIFTED")
    plain = fly_run(learned / "out", {"target": table["target"] + 0.5}, episodes=2, steps=4)
    assert moved[0].run.env.name == "shifted" and plain[0].run.env.name == "target"
    for a, b in zip(moved, plain):
        np.testing.assert_allclose(a.score, b.score, rtol=1e-6)
    assert main(["test", str(learned / "out"), "--models", str(learned / "winds.toml"),
                 "--env", "no_such_env", "--out", str(learned / "o2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_env" in err[0]


def test_a_runs_variants_share_one_compiled_test(learned):
    from mcem_jax.experiments.testset import _PROGRAMS, _program

    _PROGRAMS.clear()
    # the shape of the plain test above: one program for both when this worker ran it
    tested = fly_run(learned / "out", {"target": np.array([0.0, 0.3])}, episodes=2, steps=4)
    assert len(tested) == 2 and tested[0].run.policy is not tested[1].run.policy
    program = _program(tested[1].run.env, tested[1].run.policy, 2, 4)
    assert len(_PROGRAMS) == 1 and program._cache_size() == 1        # traced once


@pytest.mark.parametrize("script, argv, kept", [
    ("reproduce_generalized.py", ["--draw-winds", "{tmp}"],
     ["configs/winds/helicopter_train.csv", "configs/winds/helicopter_test.csv"]),
    ("reproduce_robba_transfer.py", ["--draw-models", "{tmp}/test.csv"],
     ["configs/robba_models/test.csv"]),
])
def test_the_kept_test_models_are_the_scripts_draws(tmp_path, script, argv, kept):
    """The repository's training and test models are what the scripts draw with their fixed
    seeds (kept, so that every reader tests on the same ones)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(root / "scripts" / script),
                    *[a.format(tmp=tmp_path) for a in argv]], check=True, cwd=root / "scripts",
                   capture_output=True)
    for path in kept:
        assert (tmp_path / Path(path).name).read_text() == (root / path).read_text()


@pytest.mark.slow
def test_the_generalized_helicopter_script_runs_and_its_verdicts_are_its_numbers(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    script = [sys.executable, str(root / "scripts" / "reproduce_generalized.py")]
    # the variants every verdict reads: the calm ones, PoWER's per-rollout winds, a shared one
    # per method (7 of the config's 21)
    chosen = ["power_calm", "mcem_calm", "cmaes_calm", "power_winds", "power_scenarios",
              "mcem_cvar", "cmaes_scenarios"]
    subprocess.run([*script, "--seeds", "1", "--out", str(tmp_path), "--set",
                    "train.iterations=1", "--set", "train.eval_rollouts=1", "--set",
                    "train.eval_steps=50", "--variants", *chosen],
                   check=True, cwd=root / "scripts", capture_output=True)
    record = json.loads((tmp_path / "generalized_results.json").read_text())
    page = (tmp_path / "generalized_results.md").read_text()
    assert set(record["variants"]) == set(chosen) and "--variants " + " ".join(chosen) in page
    assert (tmp_path / "img" / "generalized_test.png").is_file()
    bad = subprocess.run([*script, "--out", str(tmp_path / "bad"), "--variants", "power_calm",
                          "nope"], cwd=root / "scripts", capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "--variants: unknown ['nope']" in bad.stderr and not (tmp_path / "bad").exists()
    bad = subprocess.run([*script, "--out", str(tmp_path / "bad"), "--set",
                          'algo.variance="adapt"'], cwd=root / "scripts", capture_output=True,
                         text=True)           # a key CMA-ES's variants do not take
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "algo.variance" in bad.stderr and not (tmp_path / "bad").exists()
    calm, wind = record["variants"]["power_calm"], record["variants"]["power_winds"]
    met = wind["summary"]["crashes"] == 0 and wind["summary"]["mean"] > calm["summary"]["mean"]
    assert ("): met.**" if met else "): not met.**") in page
    assert f"{wind['summary']['mean']:.0f}" in page and len(wind["by_model"]) == 100
    # issue 46's target per method: its best shared-winds variant against the best calm one
    v = record["variants"]
    best = max(("power_calm", "mcem_calm", "cmaes_calm"), key=lambda n: v[n]["summary"]["mean"])
    for method, prefix in (("PoWER", "power_"), ("MCEM", "mcem_"), ("CMA-ES", "cmaes_")):
        shared = max((n for n in v if n.startswith(prefix) and ("scenarios" in n or "cvar" in n)),
                     key=lambda n: v[n]["summary"]["mean"])
        r, b = v[shared]["summary"], v[best]["summary"]
        met = (r["mean"] > b["mean"] and r["crashes"] == 0
               and r["worst_model"]["mean"] > b["worst_model"]["mean"])
        verdict = f"  - {method}: {'met' if met else 'not met'}. Its best, {v[shared]['label']}:"
        assert verdict in page


def test_the_shared_winds_verdict_lists_every_try_with_its_gap(monkeypatch):
    """reproduce_generalized's verdict on issue 46's target: per method its best shared-winds
    variant against the best calm one, and every shared-winds variant tried with its gap."""
    import sys
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    sys.modules.pop("reproduce_generalized", None)
    import reproduce_generalized as g

    def variant(label, mean, worst, crashes=0):
        return dict(label=label, per_seed_mean=[mean], summary=dict(
            mean=mean, crashes=crashes, worst_model=dict(mean=worst)))
    v = {"cmaes_calm": variant("calm", -800.0, -1700.0),
         "power_calm": variant("p calm", -9000.0, -20000.0),
         "power_winds": variant("p winds", -7000.0, -21000.0),
         "power_scenarios": variant("p shared", -3000.0, -8000.0),
         "power_scenarios_long": variant("p long", -700.0, -1500.0),
         "cmaes_scenarios": variant("c shared", -500.0, -1000.0, crashes=3)}
    lines = g.scenario_verdicts(v)
    assert "calm: -800 over the test winds, worst wind -1700" in lines[0]
    assert lines[1].startswith("  - PoWER: met. Its best, p long: -700 (+100)")
    assert lines[2] == ("    Tried: p shared -3000 (-2200, 0 crashed); p long -700 (+100, "
                        "0 crashed).")
    assert lines[3].startswith("  - CMA-ES: not met. Its best, c shared: -500 (+300)")
    assert len(lines) == 4                     # one CMA-ES try: no list; MCEM: none tried
