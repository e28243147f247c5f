"""A method written only as ask, a reducer and tell (tests/user_problem/reward_weighted.py)
runs everywhere: its update is derived (mcem_jax.training.driver.from_ask_tell), and run, sweep and a
session of the same config, seed and rollouts learn the same parameters."""

import csv
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flown

from mcem_jax.cli import main
from mcem_jax.core.base import Results
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.session import open_session

HERE = Path(__file__).resolve().parent / "user_problem"

CONFIG = """
[env]
name = "point_mass:ENV"
target = 1.0
[algo]
name = "reward_weighted:METHOD"
rollouts = 8
T = 30
sigma = 0.4
beta = 3.0
[train]
iterations = 3
seeds = 1
seed = 4
eval_rollouts = 2
eval_steps = 30
"""


@pytest.fixture
def project(tmp_path, monkeypatch):
    folder = tmp_path / "project"
    folder.mkdir()
    for name in ("point_mass.py", "reward_weighted.py"):
        shutil.copy(HERE / name, folder / name)
    (folder / "rw.toml").write_text(CONFIG)
    monkeypatch.chdir(tmp_path)
    return folder


def fly(run, plan, hp):
    """A plan's rollouts flown in JAX step by step and recorded, as a robot would report them."""
    _, traj = flown(run.env, run.policy, plan.theta, jnp.zeros_like(plan.theta),
                    plan.horizons, plan.keys, hp.env, T_max=int(plan.steps), eps=plan.eps,
                    trajectory=True)
    return traj


def test_tell_on_the_recorded_rollouts_of_ask_equals_the_derived_update(project):
    run = load_runs(project / "rw.toml")[0]
    alg = run.method.make(run.env, run.policy, run.config)
    hp = jax.tree.map(jnp.asarray, run.hparams)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    for i in range(3):
        key = jax.random.key(i)
        plan = jax.jit(alg.ask)(state, key, hp)
        traj = fly(run, plan, hp)
        told, m_told = jax.jit(alg.tell)(state, plan, Results(traj.reward, traj.mask), hp)
        new, m_new = jax.jit(alg.update)(state, key, hp)
        # one reducer over the same steps; the two programs round apart at most
        np.testing.assert_allclose(np.asarray(told.theta), np.asarray(new.theta), rtol=1e-5,
                                   atol=1e-6)
        np.testing.assert_array_equal(np.asarray(m_told.env_steps), np.asarray(m_new.env_steps))
        assert float(m_new.step_norm) > 0
        state = new


def test_run_sweep_and_a_session_learn_the_same_parameters(project, capsys):
    cfg = project / "rw.toml"
    assert main(["run", str(cfg), "--out", "r", "--quiet"]) == 0
    got = list(csv.DictReader(Path("r/metrics.csv").open()))
    final = [r for r in got if r["iteration"] == "3"][0]
    assert int(final["rollouts"]) == 3 * 8
    assert main(["sweep", str(cfg), "--grid", "algo.beta=1.0,3.0", "--out", "s",
                 "--quiet"]) == 0
    assert "1 compiled program(s)" in capsys.readouterr().out
    # a session of the same config: its plans flown here, its metrics.csv run's
    session = open_session(project / "session", cfg)
    for _ in range(3):
        plan = session.ask()
        traj = fly(session.run, plan, session.hp)
        r = np.asarray(traj.reward)[..., 0]
        session.tell(dict(iteration=int(plan.iteration),
                          rewards=[r[i, :h + 1].tolist()
                                   for i, h in enumerate(np.asarray(plan.horizons))]))
    theta_run = np.array([float(final[f"theta_{j}"]) for j in range(3)])
    np.testing.assert_allclose(np.asarray(session.state.theta), theta_run, rtol=1e-5, atol=1e-6)
    mine = list(csv.DictReader((project / "session" / "metrics.csv").open()))
    for a, b in zip(mine, got):
        assert (a["iteration"], a["rollouts"], a["env_steps"]) == (
            b["iteration"], b["rollouts"], b["env_steps"])
        np.testing.assert_allclose([float(a[f"theta_{j}"]) for j in range(3)],
                                   [float(b[f"theta_{j}"]) for j in range(3)], rtol=1e-5, atol=1e-6)
    assert len(mine) == len(got) == 4


@pytest.mark.slow
def test_it_learns_cartpole_through_gymnasium(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    monkeypatch.chdir(tmp_path)
    for name in ("reward_weighted.py",):
        shutil.copy(HERE / name, tmp_path / name)
    cfg = tmp_path / "cp.toml"
    cfg.write_text('[env]\nname = "gymnasium:CartPole-v1"\n[policy]\nname = "linear"\n'
                   '[algo]\nname = "reward_weighted:METHOD"\nrollouts = 20\nT = 100\n'
                   'sigma = 0.5\n[train]\niterations = 4\nseeds = 1\neval_rollouts = 5\n'
                   'eval_steps = 100\n')
    runs = load_runs(cfg)
    from mcem_jax.training.loop import train
    res = train(runs[0], progress=False)
    assert res["rollouts"][0, -1] == 4 * 20
    assert res["eval_return"][0, -1] > res["eval_return"][0, 0]
