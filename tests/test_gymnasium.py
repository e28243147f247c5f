"""gymnasium environments by name, flown outside JAX through ask/tell: run, sweep, errors."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from mcem_jax.cli import main  # noqa: E402
from mcem_jax.experiments.config import load_runs  # noqa: E402
from mcem_jax.training.loop import train  # noqa: E402

CARTPOLE = """
title = "CartPole"
[env]
name = "gymnasium:CartPole-v1"
[policy]
name = "linear"
[algo]
name = "power"
rollouts = 8
H = 200
sigma = 0.5
exploration = "episode"
[train]
iterations = 6
seeds = 2
eval_rollouts = 3
eval_steps = 200
"""


@pytest.mark.slow
def test_power_learns_cartpole_and_seeded_runs_repeat(tmp_path):
    (tmp_path / "cp.toml").write_text(CARTPOLE)
    run = load_runs(tmp_path / "cp.toml")[0]
    a, b = train(run, progress=False), train(run, progress=False)
    np.testing.assert_array_equal(a["theta"], b["theta"])
    np.testing.assert_array_equal(a["eval_return"], b["eval_return"])
    y = a["eval_return"]
    assert y.shape == (2, 7) and np.all(y[:, -1] > 3 * y[:, 0])    # learned to balance longer
    assert np.all(np.diff(a["env_steps"], axis=1) > 0) and a["rollouts"][0, -1] == 48


@pytest.mark.slow
def test_run_and_sweep_commands_write_what_they_write_for_jax_environments(tmp_path, capsys):
    (tmp_path / "cp.toml").write_text(CARTPOLE.replace("iterations = 6", "iterations = 2"))
    assert main(["run", str(tmp_path / "cp.toml"), "--out", str(tmp_path / "run"),
                 "--quiet"]) == 0
    assert {"config.toml", "metrics.csv", "learning_curve.png"} <= {
        p.name for p in (tmp_path / "run").iterdir()}
    assert main(["sweep", str(tmp_path / "cp.toml"), "--grid", "algo.sigma=0.3,1.0",
                 "--out", str(tmp_path / "sw"), "--quiet"]) == 0
    points = (tmp_path / "sw" / "points.csv").read_text().splitlines()
    assert len(points) == 3
    # rerun: both points come from the store
    assert main(["sweep", str(tmp_path / "cp.toml"), "--grid", "algo.sigma=0.3,1.0",
                 "--out", str(tmp_path / "sw"), "--quiet"]) == 0
    assert "2 already in" in capsys.readouterr().out


@pytest.mark.parametrize("sets, fragment", [
    (['env.name="gymnasium:NoSuchEnv-v0"'], "gymnasium cannot make it"),
    (['env.name="gymnasium:Pendulum-v1"'], "negative reward"),
    (['env.name="gymnasium:Pendulum-v1"'], "Set algo.kl_bound"),
    (['env.name="gymnasium:Pendulum-v1"', "env.reward_exp=-1.0"], "env.reward_exp must be >= 0"),
    (["env.reward_scale=2.0"], "reward_scale"),
    (["env.workers=0"], "env.workers must be in 1..256"),
    (["env.return_exp=-2.0"], "env.return_exp must be >= 0"),
    (["env.return_exp=2.0", "env.reward_exp=1.0"], "set one"),
])
def test_bad_gymnasium_configs_are_one_line(tmp_path, capsys, sets, fragment):
    (tmp_path / "cp.toml").write_text(CARTPOLE.replace("iterations = 6", "iterations = 1"))
    argv = ["run", str(tmp_path / "cp.toml"), "--out", str(tmp_path / "o"), "--quiet"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mcem-jax: error:") and fragment in err[0], err


@pytest.mark.slow
def test_a_pendulum_learns_from_an_explicit_reward_transform(tmp_path):
    """Pendulum's reward is a cost (<= 0): with env.reward_exp, EM learns from exp(r / s),
    and the learning curve still reports the raw return."""
    text = (CARTPOLE.replace("CartPole-v1", "Pendulum-v1").replace("H = 200", "H = 50")
            .replace("eval_steps = 200", "eval_steps = 50").replace("iterations = 6",
                                                                    "iterations = 2"))
    (tmp_path / "p.toml").write_text(text.replace('name = "gymnasium:Pendulum-v1"',
                                                  'name = "gymnasium:Pendulum-v1"\n'
                                                  'reward_exp = 2.0'))
    res = train(load_runs(tmp_path / "p.toml")[0], progress=False)
    assert np.all(res["eval_return"] < 0) and np.all(np.isfinite(res["theta"]))
    assert json.dumps(res["eval_return"].tolist())


def test_landscape_and_flights_say_they_need_a_jax_environment(tmp_path, capsys):
    text = CARTPOLE + "\n[landscape]\nparams = [0, 1]\nx = [-1.0, 1.0]\ny = [-1.0, 1.0]\n"
    (tmp_path / "cp.toml").write_text(text)
    for command in ("landscape", "flights"):
        assert main([command, str(tmp_path / "cp.toml"), "--out", str(tmp_path / command)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "needs a JAX environment" in err[0], err


def test_a_method_without_ask_tell_is_refused_on_a_gymnasium_environment(tmp_path, capsys):
    # a user's method without ask/tell (tests/user_problem/random_search.py)
    shutil.copy(Path(__file__).parent / "user_problem" / "random_search.py", tmp_path)
    (tmp_path / "rs.toml").write_text('[env]\nname = "gymnasium:CartPole-v1"\n[algo]\n'
                                      'name = "random_search:METHOD"\n[train]\niterations = 1\n')
    assert main(["run", str(tmp_path / "rs.toml"), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs a method with ask/tell" in err[0], err


@pytest.mark.parametrize("algo", [["algo.name=\"cem\"", "algo.elite=3"],
                                  ["algo.name=\"reinforce\"", "algo.lr=0.001"],
                                  ["algo.name=\"power\"", "algo.kl_bound=1.0"],
                                  pytest.param(["algo.name=\"mcem\"", "algo.kl_bound=2.0",
                                                "algo.T_max=200"], marks=pytest.mark.slow)])
def test_cem_and_gradient_methods_take_a_gymnasiums_raw_negative_rewards(tmp_path, algo):
    """Pendulum's rewards are costs (< 0): refused by EM without algo.kl_bound, fine for CEM,
    REINFORCE and EM with it, which run on it through the same ask/tell loop untransformed."""
    (tmp_path / "cp.toml").write_text(CARTPOLE.replace("gymnasium:CartPole-v1",
                                                       "gymnasium:Pendulum-v1")
                                      .replace('exploration = "episode"\n', "")
                                      .replace("iterations = 6", "iterations = 2"))
    runs = load_runs(tmp_path / "cp.toml", algo)
    out = train(runs[0], progress=False)
    assert np.all(out["eval_return"] < 0) and np.all(np.isfinite(out["eval_return"]))
    assert np.all(out["theta"][:, -1] != out["theta"][:, 0])        # it took steps


def test_worker_processes_fly_the_numbers_of_one_process():
    """env.workers = W splits the copies over W processes, each seeded as in one vector
    environment: the same rewards, masks and returns, bit for bit."""
    from mcem_jax.envs.gymnasium_adapter import GymParams
    from mcem_jax.experiments.registry import get_env

    ext = get_env("gymnasium:CartPole-v1").external
    rng = np.random.default_rng(1)
    m, T = 7, 60
    params = rng.normal(size=(m, T, 4))
    horizons = rng.integers(10, T, m)
    act = lambda th, obs: np.einsum("md,md->m", th, obs)[:, None]
    try:
        one = ext.fly(act, params, horizons, T, 3, GymParams())
        for W in (2, 3):
            got = ext.fly(act, params, horizons, T, 3, GymParams(workers=W))
            for a, b in zip(one, got):
                np.testing.assert_array_equal(a, b)
        assert len(ext._vectors[(m, 3)].procs) == 2          # and the third part here
    finally:
        ext.close()
    assert not ext._vectors


@pytest.mark.slow
def test_a_run_with_workers_is_the_run_without(tmp_path):
    (tmp_path / "cp.toml").write_text(CARTPOLE.replace("iterations = 6", "iterations = 2"))
    one = train(load_runs(tmp_path / "cp.toml")[0], progress=False)
    two = train(load_runs(tmp_path / "cp.toml", ["env.workers=2"])[0], progress=False)
    for key in ("theta", "eval_return", "env_steps"):
        np.testing.assert_array_equal(one[key], two[key])


@pytest.mark.slow
def test_a_short_locomotion_run_of_every_variant(tmp_path):
    """configs/locomotion.toml's variants on Swimmer-v5 (every one normalising its
    observations, one an MLP), shortened to 2 iterations of 60-step rollouts: each flies,
    counts its steps and saves a normaliser learned from the rollouts; ``--page-only``'s page
    names every variant."""
    import sys
    import tomllib

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import compare_locomotion as loco

    raw = tomllib.loads(loco.CONFIG.read_text())
    for v in raw["variants"].values():
        v["algo"].update({"T_max" if v["algo"]["name"] == "mcem" else "H": 60})
    raw["train"].update(iterations=2, seeds=1, eval_steps=60)
    rows = []
    for run in load_runs(raw):
        res = train(run, progress=False)
        assert np.all(np.isfinite(res["eval_return"])), run.name
        assert int(res["env_steps"][0, -1]) > 0
        assert res["obs_shift"].shape == (1, 8) and np.any(res["obs_shift"] != 0), run.name
        assert np.all(res["obs_scale"] > 0)
        rows.append(loco.summarise("Swimmer-v5", run, res))
    assert {r["variant"] for r in rows} == {"ars", "power", "mcem", "cmaes", "ars_mlp", "power_kl",
                                           "mcem_kl", "reps", "more"}
    assert next(r for r in rows if r["variant"] == "ars_mlp")["params"] > 100
    md = loco.page({"command": "test", "commit": "x", "machine": "y", "date": "z",
                    "tasks": {"Swimmer-v5": dict(iterations=2, seeds=1, sets=[], rows=rows,
                                                 results={})}})
    assert all(r["label"] in md for r in rows) and "Target" in md


def test_the_locomotion_budget_in_steps_keeps_the_old_budgets_rows_as_earlier(tmp_path):
    """scripts/compare_locomotion.py: HalfCheetah and Hopper train to 1,000,000 environment
    steps per seed (``train.env_steps``, every variant), on Ray with ``--backend ray``; rows
    measured at another budget move to the earlier rows with their commit, settings and steps
    per second, and rows at today's budget stay."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import compare_locomotion as loco

    assert loco.task_budget("HalfCheetah-v5", None) == (None, 1_000_000)
    assert loco.task_budget("HalfCheetah-v5", 12) == (12, 192_000)
    assert loco.task_budget("Swimmer-v5", None) == (25, 400_000)
    runs, sets = loco.task_runs("Hopper-v5", 2, None, "ray")
    assert "train.env_steps=1000000" in sets and 'flights.backend="ray"' in sets
    assert {(r.env_steps, r.iterations, r.seeds, r.flights.backend, r.flights.workers)
            for r in runs} == {(1_000_000, loco.TASKS["Hopper-v5"]["cap"], 2, "ray", 2)}
    row = dict(variant="power", label="PoWER", final_mean=423.5, final_sd=607.2,
               steps_per_s=5658.0)
    old = dict(iterations=12, seeds=5, sets=["train.iterations=12"], rows=[row],
               results={"power": {}})
    got = loco.task_record(old, "9b52034", "HalfCheetah-v5", 5, None, 1_000_000, sets)
    assert got["rows"] == [] and got["results"] == {} and got["budget_steps"] == 1_000_000
    assert got["earlier"] == [dict(row, commit="9b52034", sets=["train.iterations=12"])]
    line = loco.earlier_line(got["earlier"], sets)
    assert "PoWER at commit 9b52034 (`train.iterations=12`): 423.5 +- 607.2, 5658 env steps" \
        in line
    kept = loco.task_record(dict(got, rows=[row]), "x", "HalfCheetah-v5", 5, None, 1_000_000,
                            sets)
    assert kept["rows"] == [row] and kept["earlier"] == got["earlier"]
    assert loco.task_record(kept, "x", "HalfCheetah-v5", 3, None, 1_000_000, sets)["rows"] == []
    # the wall time per step against each variant's last row measured before, and which are
    # slower
    now = [dict(row, steps_per_s=7605.0), dict(row, variant="ars", label="ARS",
                                              steps_per_s=6000.0)]
    before = [dict(row, steps_per_s=1.0), row, dict(row, variant="ars", label="ARS",
                                                    steps_per_s=8000.0)]
    speed = loco.speed_line(now, before, sets)
    assert "PoWER 0.74x (7605 against 5658 steps/s)" in speed and "ARS 1.33x" in speed
    assert speed.endswith("Slower per step now: ARS.")
    assert loco.speed_line(now[:1], before[:2], sets).endswith("at most the time per step "
                                                               "measured before.")
    assert loco.speed_line(now, [], sets) is None
    # a row measured again at today's settings (a --rerun's old row) is listed, not compared
    again = [*before, dict(row, steps_per_s=9000.0, commit="5b4cc2f", sets=sets)]
    assert loco.speed_line(now, again, sets) == speed
    assert ("PoWER at commit 5b4cc2f (today's settings, a row measured again): 423.5 +- "
            "607.2, 9000 env steps / s") in loco.earlier_line(again[-1:], sets)
    # issue 45's checks at the step budget: a default-kl_bound row against its tuned row, the
    # best EM-family row at defaults against the best black-box row
    r = lambda v, m, sd: dict(variant=v, label=v, final_mean=0.0, final_sd=0.0, budget_mean=m,
                              budget_sd=sd)
    rows = [r("power", 100.0, 10.0), r("power_kl", 91.0, 1.0), r("mcem", 50.0, 5.0),
            r("mcem_kl", 40.0, 1.0), r("ars", 120.0, 20.0), r("reps", 101.0, 1.0)]
    tuning, peers = loco.scale_free_lines(rows)
    assert "power_kl 91.0 against power 100.0 +- 10.0: reached" in tuning
    assert "mcem_kl 40.0 against mcem 50.0 +- 5.0: short by 5.0" in tuning
    assert "reps 101.0 against ars 120.0 +- 20.0: within one sd of it" in peers
    assert "not run: more" in peers
    assert "below it by 21.0" in loco.scale_free_lines([r("ars", 120.0, 20.0),
                                                         r("reps", 79.0, 1.0)])[0]
    assert loco.scale_free_lines(rows[:1]) == []
    # a --note adds to the conditions already recorded, once
    assert loco.join_notes(None, "b") == "b" and loco.join_notes("a", "b") == "a; b"
    assert loco.join_notes("a; b", "b") == "a; b"
    # the gymnasium page's own pairs (MCEM's tuned row is mcem_long) and black box (CEM)
    import reproduce_gymnasium as gym
    rows = [r("mcem_long", 100.0, 10.0), r("mcem_kl", 95.0, 1.0), r("cem", 120.0, 20.0),
            r("more", 130.0, 1.0), r("ars", 200.0, 1.0)]
    tuning, peers = loco.scale_free_lines(rows, gym.KL_ROWS, gym.BLACK_BOX, "final return")
    assert "mcem_kl 95.0 against mcem_long 100.0 +- 10.0: reached" in tuning
    assert "final return): more 130.0 against cem 120.0 +- 20.0: above it" in peers
    # the helicopter's: helicopter_kl's rows against helicopter's tuned ones, and CEM's
    heli = __import__("reproduce_helicopter")
    flown = lambda *means: dict(learned=[dict(mean=m) for m in means])
    record = {"helicopter/power": flown(-150.0, -160.0), "helicopter/mcem": flown(-300.0, -280.0),
              "helicopter_kl/power_kl": flown(-170.0, -180.0), "helicopter_kl/reps": flown(-140.0),
              "helicopter_wind/north3": flown(-1.0)}
    (tmp_path / "ablations_results.json").write_text(json.dumps({"problems": {"helicopter": {
        "tuning": {"CEM": {"tuned": {"final_mean": -349.0, "final_sd": 33.0}}}}}}))
    tuning, _, peers, _ = heli.scale_free(record, tmp_path)
    assert "helicopter_kl/power_kl -175.0 against helicopter/power -155.0 +- 5.0: short by 15.0" \
        in tuning and "mcem" not in tuning
    assert "helicopter_kl/reps -140.0 against CEM, tuned on 9 points (ablations) -349.0" in peers
    assert heli.scale_free({k: v for k, v in record.items() if "_kl" not in k},
                           tmp_path) == []


def test_an_episodes_return_is_one_reward_at_its_last_step():
    """``env.return_exp = s``: ``exp((R_i - max_j R_j) / s)`` at rollout i's last counted step,
    ``R_i`` summed over its counted steps; zero elsewhere, and for a rollout with none."""
    from mcem_jax.envs.gymnasium_adapter import episodic

    rewards = np.array([[1.0, 2.0, 3.0, 9.0], [0.5, 0.5, 0.0, 0.0], [4.0, 4.0, 4.0, 4.0],
                        [7.0, 7.0, 7.0, 7.0]])[..., None]
    mask = np.array([[1, 1, 1, 0], [1, 1, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0]], bool)
    out = episodic(rewards, mask, 2.0)
    R = np.array([6.0, 1.0, 16.0])                      # step 3 of rollout 0 does not count
    want = np.zeros_like(rewards)
    want[0, 2, 0], want[1, 1, 0], want[2, 3, 0] = np.exp((R - 16.0) / 2.0)
    np.testing.assert_allclose(out, want)
    assert out.max() == 1.0                             # the batch's best scores 1


def test_power_on_an_episodic_reward_is_reward_weighted_regression():
    """PoWER with one exploration a rollout, its return's transform at the last step: the
    update is ``sum_i w_i eps_i / sum_i w_i`` with ``w_i = exp((R_i - max R) / s)``."""
    import jax
    import jax.numpy as jnp

    from mcem_jax.core.base import Results
    from mcem_jax.envs.gymnasium_adapter import episodic

    run = load_runs({"env": {"name": "synthetic"},
                     "algo": {"name": "power", "rollouts": 6, "H": 5, "exploration": "episode",
                              "sigma": 0.3}})[0]
    alg = run.method.make(run.env, run.policy, run.config)
    hp = jax.tree.map(jnp.asarray, run.hparams)
    state = alg.init(jnp.asarray([0.2, -0.1], jnp.float32))
    plan = jax.jit(alg.ask)(state, jax.random.key(3), hp)
    raw = np.random.default_rng(0).normal(size=(6, 5, 1)) * 3
    mask = np.ones((6, 5), bool)
    rewards = episodic(raw, mask, 4.0)
    new, _ = jax.jit(alg.tell)(state, plan, Results(jnp.asarray(rewards, jnp.float32),
                                           jnp.asarray(mask)), hp)
    w = np.exp((raw.sum((1, 2)) - raw.sum((1, 2)).max()) / 4.0)
    eps = np.asarray(plan.eps)[:, 0]
    want = np.asarray(state.theta) + (w[:, None] * eps).sum(0) / w.sum()
    np.testing.assert_allclose(np.asarray(new.theta), want, rtol=1e-5, atol=1e-6)


def test_a_budget_of_environment_steps_holds_each_gymnasium_seed(tmp_path):
    """``train.env_steps`` on rollouts flown outside JAX: CartPole's episodes end early, so
    the seeds spend the budget at different iterations; each then holds (no more rollouts
    flown), with the unbudgeted run's numbers before."""
    from helpers import assert_held, budget_between

    (tmp_path / "cp.toml").write_text(CARTPOLE.replace("iterations = 6", "iterations = 8"))
    full = train(load_runs(tmp_path / "cp.toml")[0], progress=False)
    budget, c = budget_between(full, lo=1)
    got = train(load_runs(tmp_path / "cp.toml", [f"train.env_steps={budget}"])[0],
                progress=False)
    assert_held(got, full, budget, c)


def test_a_budgeted_batch_holds_each_run_as_alone(tmp_path):
    """Two runs trained as one batch with a budget: each run's seeds hold as they do trained
    alone (the batch ends when the last member of either has spent it, so a run's arrays may
    go on, repeating its held rows)."""
    from mcem_jax.training.loop import train_batch

    (tmp_path / "cp.toml").write_text(CARTPOLE.replace("iterations = 6", "iterations = 8"))
    # (CartPole's discrete actions are the sign of a linear function: a start, not a scale)
    runs = [load_runs(tmp_path / "cp.toml", ["train.env_steps=1500",
                                             f"policy.theta0=[0.0, 0.0, {t}, 0.0]"])[0]
            for t in (0.0, 1.0)]
    batch = train_batch(runs, progress=False)
    alones = [train(run, progress=False) for run in runs]
    assert alones[0]["iteration"][-1] != alones[1]["iteration"][-1]
    for got, alone in zip(batch, alones):
        n = alone["iteration"][-1]
        for key in ("theta", "eval_return", "env_steps"):
            np.testing.assert_array_equal(got[key][:, :n + 1], alone[key], err_msg=key)
            np.testing.assert_array_equal(
                got[key][:, n:], np.repeat(alone[key][:, -1:], got[key].shape[1] - n, 1))
