"""A learning session that outlives the process: ask/tell through files, restarts, refusals."""

import csv
import json
import shutil
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flown

from mcem_jax.cli import main
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.session import open_session
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from robot_example import evaluate, fly  # noqa: E402  (the example's NumPy robot)

SMALL = """
[env]
name = "synthetic"
noise = 0.003
[algo]
name = "mcem"
rollouts = 10
T_max = 30
elite = 4
reuse = 5
[train]
iterations = 4
seeds = 1
seed = 3
eval_steps = 30
"""


def results_of(run, session, plan):
    """The plan's rollouts flown in JAX from its keys, reported as a robot would (ragged)."""
    sigma = session.hp.sigma * session.state.sigma_scale
    _, traj = flown(run.env, run.policy, plan.theta, jnp.broadcast_to(sigma, plan.theta.shape),
                    plan.horizons, plan.keys, session.hp.env,
                    T_max=int(plan.steps), rng_block=run.config.resolved().rng_block,
                    trajectory=True)
    r = np.asarray(traj.reward)[..., 0]
    return dict(iteration=int(plan.iteration),
                rewards=[r[i, :h + 1].tolist() for i, h in enumerate(np.asarray(plan.horizons))])


LINE = SMALL.replace("reuse = 5", 'reuse = 5\nline_search = "batch"\nls_rollouts = 3\nls_max = 4')


@pytest.mark.parametrize("text", [SMALL, pytest.param(LINE, marks=pytest.mark.slow)],
                         ids=["plain", "line search"])
def test_a_session_fed_the_rollouts_of_its_plans_learns_what_run_learns(tmp_path, text):
    from mcem_jax.core.rollout import evaluate as jax_evaluate

    (tmp_path / "small.toml").write_text(text)
    run = load_runs(tmp_path / "small.toml")[0]
    session = open_session(tmp_path / "s", tmp_path / "small.toml")
    for _ in range(4):
        plan = session.ask()
        again = session.ask()                                 # asking twice: the same plan
        np.testing.assert_array_equal(np.asarray(plan.eps), np.asarray(again.eps))
        row = session.tell(results_of(run, session, plan))
        if row.get("line_search") == "pending":
            line = session.ask()
            returns = [float(jax_evaluate(run.env, run.policy, p, k, session.hp.env,
                                          n=int(line.rollouts), T=int(line.steps))[0])
                       for p, k in zip(line.points, line.keys)]
            session = open_session(tmp_path / "s")            # a restart in the middle
            session.tell(dict(iteration=int(line.iteration), returns=returns))
    res = train(run, progress=False)
    np.testing.assert_allclose(np.asarray(session.state.theta), res["theta"][0, 4], rtol=1e-5,
                               atol=1e-6)
    # its metrics.csv has run's columns and, but for the evaluation it does not fly, run's rows
    from mcem_jax.experiments.records import header, result_rows

    lines = (tmp_path / "s" / "metrics.csv").read_text().splitlines()
    assert lines[0].split(",") == header(run.policy.n_params)
    got = [r.split(",") for r in lines[1:]]
    want = [[str(v) for v in r] for r in result_rows(run.name, run.seed, res)]
    assert len(got) == len(want) == 5
    for g, w in zip(got, want):
        assert g[:5] == w[:5]                          # variant, seed, iteration, counts
        assert g[5] == "nan"                           # no evaluation flown
        np.testing.assert_allclose(np.asarray(g[6:], float), np.asarray(w[6:], float),
                                   rtol=1e-4, atol=1e-6)


def _drive(folder, config, asks, kill_after_ask=None, shift=0.0):
    """The command line as a robot's program drives it; each call loads the session anew
    (``shift``: added to every reward)."""
    for a in range(asks):
        assert main(["ask", str(folder)] + (["--config", str(config)] if a == 0 else [])) == 0
        if a == kill_after_ask:
            # the program dies here; its restart asks again and gets the pending plan back
            before = (folder / "plan.json").read_text()
            assert main(["ask", str(folder)]) == 0
            assert (folder / "plan.json").read_text() == before
        plan = json.loads((folder / "plan.json").read_text())
        rng = np.random.default_rng(a)
        res = (dict(iteration=plan["iteration"],
                    rewards=[[r + shift for r in row] for row in fly(plan, rng)])
               if plan["kind"] == "rollouts" else
               dict(iteration=plan["iteration"], returns=evaluate(plan, rng)))
        (folder / "results.json").write_text(json.dumps(res))
        assert main(["tell", str(folder), str(folder / "results.json")]) == 0
    return (folder / "metrics.csv").read_text()


def test_a_tell_repeated_after_a_crash_before_the_save_replaces_its_metrics_row(tmp_path,
                                                                              capsys):
    """A program killed after metrics.csv was written but before state.npz: the restarted
    program tells the same results again, and the iteration keeps one row."""
    (tmp_path / "small.toml").write_text(SMALL)
    folder = tmp_path / "s"
    assert main(["ask", str(folder), "--config", str(tmp_path / "small.toml")]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    res = dict(iteration=0, rewards=fly(plan, np.random.default_rng(0)))
    (tmp_path / "r.json").write_text(json.dumps(res))
    before = (folder / "state.npz").read_bytes()
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 0
    once = (folder / "metrics.csv").read_text()
    (folder / "state.npz").write_bytes(before)              # the save never happened
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 0
    assert (folder / "metrics.csv").read_text() == once and len(once.splitlines()) == 3


@pytest.mark.parametrize("text, asks, kill", [(SMALL, 3, 1),
                                              pytest.param(LINE, 6, 3, marks=pytest.mark.slow)],
                         ids=["plain", "line search"])
def test_killed_between_ask_and_tell_it_resumes_with_the_same_numbers(tmp_path, capsys, text,
                                                                      asks, kill):
    (tmp_path / "small.toml").write_text(text)
    whole = _drive(tmp_path / "a", tmp_path / "small.toml", asks)
    resumed = _drive(tmp_path / "b", tmp_path / "small.toml", asks, kill_after_ask=kill)
    assert whole == resumed and len(whole.splitlines()) == 5


@pytest.fixture()
def asked(tmp_path, capsys):
    (tmp_path / "small.toml").write_text(SMALL)
    folder = tmp_path / "s"
    assert main(["ask", str(folder), "--config", str(tmp_path / "small.toml")]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    capsys.readouterr()
    return tmp_path, folder, plan


def _one_line_error(capsys, fragment):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mcem-jax: error:") and fragment in err[0], err


def test_bad_results_are_one_line_and_leave_the_session_unchanged(asked, capsys):
    tmp, folder, plan = asked
    good = fly(plan, np.random.default_rng(0))
    nan = [list(r) for r in good]
    nan[2][0] = float("nan")
    neg = [list(r) for r in good]
    neg[4][1] = -0.5
    long = [list(r) for r in good]
    long[0] = [0.1] * 31
    cases = [
        (dict(iteration=7, rewards=good), "pending plan is iteration 0"),
        (dict(rewards=good), "results.iteration"),
        (dict(iteration=0), "results.rewards is missing"),
        (dict(iteration=0, rewards=good[:9]), "must hold 10 rollouts"),
        (dict(iteration=0, rewards=nan), "rewards[2] has a NaN or inf at step 0"),
        (dict(iteration=0, rewards=neg), "rewards[4] has a negative reward at step 1"),
        (dict(iteration=0, rewards=long), "at most 30 steps"),
        (dict(iteration=0, rewards=[["a"]] * 10), "rewards[0] must hold numbers, got 'a'"),
        (dict(iteration=0, rewards=good, failed=[True] * 3), "failed must be 10 booleans"),
        (dict(iteration=0, rewards=good, failed=[1] * 10), "failed must be 10 booleans"),
        # a schema, not a traceback or a silent cast (issue: results files)
        (dict(iteration="abc", rewards=good), "iteration must be an integer"),
        (dict(iteration=[], rewards=good), "iteration must be an integer"),
        (dict(iteration={}, rewards=good), "iteration must be an integer"),
        (dict(iteration=float("inf"), rewards=good), "iteration must be an integer"),
        (dict(iteration=float("nan"), rewards=good), "iteration must be an integer"),
        (dict(iteration=0.0, rewards=good), "iteration must be an integer"),
        (dict(iteration=True, rewards=good), "iteration must be an integer"),
        (dict(iteration=0, rewards=[[3e38] * 5] * 10), "total |r|"),
        (dict(iteration=0, rewards=[[1e39] * 5] * 10), "not a finite float32"),
        (dict(iteration=0, rewards=[[True] * 5] * 10), "must hold numbers, got True"),
        (dict(iteration=0, rewards=[["1.0"] * 5] * 10), "must hold numbers, got '1.0'"),
        (dict(iteration=0, rewards=[[None] * 5] * 10), "must hold numbers, got None"),
    ]
    state = (folder / "state.npz").read_bytes()
    for results, fragment in cases:
        (tmp / "r.json").write_text(json.dumps(results))
        assert main(["tell", str(folder), str(tmp / "r.json")]) == 2, fragment
        _one_line_error(capsys, fragment)
        assert (folder / "state.npz").read_bytes() == state, fragment
    (tmp / "r.json").write_text("{not json")
    assert main(["tell", str(folder), str(tmp / "r.json")]) == 2
    _one_line_error(capsys, "not a results file")
    (tmp / "r.json").write_text(json.dumps([0, good]))
    assert main(["tell", str(folder), str(tmp / "r.json")]) == 2
    _one_line_error(capsys, "a results file is a JSON object")
    # NPZ: the arrays' dtypes are checked too
    rect = np.asarray([r[:5] + [0.0] * (5 - len(r[:5])) for r in good])
    for arrays, fragment in [
            (dict(iteration=np.int64(0), rewards=rect.astype(complex)), "dtype complex128"),
            (dict(iteration=np.int64(0), rewards=rect > 0), "dtype bool"),
            (dict(iteration=np.float64(0), rewards=rect), "iteration must be an integer"),
            (dict(iteration=np.int64(0), rewards=rect, failed=np.zeros(10, int)),
             "failed must be 10 booleans")]:
        np.savez(tmp / "r.npz", **arrays)
        assert main(["tell", str(folder), str(tmp / "r.npz")]) == 2, fragment
        _one_line_error(capsys, fragment)
    assert (folder / "state.npz").read_bytes() == state
    assert main(["tell", str(folder), str(tmp / "missing.json")]) == 2
    _one_line_error(capsys, "not found")
    # a NaN rollout marked failed is left out; then a second tell has no plan to answer
    failed = [False] * 10
    failed[2] = True
    (tmp / "r.json").write_text(json.dumps(dict(iteration=0, rewards=nan, failed=failed)))
    assert main(["tell", str(folder), str(tmp / "r.json")]) == 0
    capsys.readouterr()
    assert main(["tell", str(folder), str(tmp / "r.json")]) == 2
    _one_line_error(capsys, "no plan is pending")


def test_a_session_refuses_foreign_state_and_configs_it_cannot_serve(asked, capsys):
    tmp, folder, _ = asked
    other = tmp / "other.toml"
    other.write_text(SMALL.replace("rollouts = 10", "rollouts = 12"))
    assert main(["ask", str(tmp / "o"), "--config", str(other)]) == 0
    capsys.readouterr()
    shutil.copy(tmp / "o" / "state.npz", folder / "state.npz")
    assert main(["ask", str(folder)]) == 2
    _one_line_error(capsys, "from another config")
    (folder / "state.npz").write_bytes(b"garbage")
    assert main(["ask", str(folder)]) == 2
    _one_line_error(capsys, "not a session state file")
    assert main(["ask", str(tmp / "new")]) == 2
    _one_line_error(capsys, "give --config")
    assert main(["ask", str(tmp / "o"), "--config", str(other)]) == 2
    _one_line_error(capsys, "leave out --config")
    # a user's method without ask/tell (tests/user_problem/random_search.py)
    shutil.copy(Path(__file__).parent / "user_problem" / "random_search.py", tmp)
    for text, fragment in [('[env]\nname = "synthetic"\n[algo]\nname = "random_search:METHOD"\n',
                            "has no ask/tell"),
                           (SMALL.replace('"mcem"', '"mcem"\nrng_block = 0\nrollouts2 = 1'),
                            "rollouts2")]:
        bad = tmp / "bad.toml"
        bad.write_text(text)
        assert main(["ask", str(tmp / "bad"), "--config", str(bad)]) == 2
        _one_line_error(capsys, fragment)


def test_a_session_of_your_own_environment_finds_its_module_when_reopened(tmp_path, monkeypatch,
                                                                          capsys):
    """The module beside the starting config is found again by later asks and tells, from
    another working directory and a fresh module cache."""
    project = tmp_path / "proj"
    project.mkdir()
    (project / "mine_env.py").write_text(
        "import jax.numpy as jnp\n"
        "from typing import NamedTuple\n"
        "from mcem_jax import Env\n"
        "class P(NamedTuple):\n    target: float = 1.0\n"
        "def reset(key, p):\n    return jnp.zeros(1), jnp.ones(2)\n"
        "def step(s, a, key, p):\n"
        "    x = s + 0.1 * a\n"
        "    return x, jnp.concatenate([x, jnp.ones(1)]), jnp.exp(-(x - p.target) ** 2), False\n"
        "ENV = Env(name='mine', reset=reset, step=step, params_type=P, obs_size=2, "
        "action_size=1)\n")
    (project / "mine.toml").write_text('[env]\nname = "mine_env:ENV"\n[algo]\nname = "power"\n'
                                       'rollouts = 4\nH = 10\n')
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "sess"
    assert main(["ask", str(folder), "--config", str(project / "mine.toml")]) == 0
    sys.modules.pop("mine_env", None)
    monkeypatch.syspath_prepend(str(tmp_path))           # anything but the project folder
    while str(project) in sys.path:
        sys.path.remove(str(project))
    plan = json.loads((folder / "plan.json").read_text())
    (tmp_path / "r.json").write_text(json.dumps(dict(
        iteration=0, rewards=[[0.5] * (h + 1) for h in plan["horizons"]])))
    assert main(["tell", str(folder), str(tmp_path / "r.json")]) == 0, capsys.readouterr().err
    assert "mine_env" in sys.modules
    sys.modules.pop("mine_env", None)


@pytest.mark.slow
def test_the_example_robot_program_learns_cartpole_through_the_files(tmp_path):
    """scripts/robot_example.py --robot cartpole: gymnasium's CartPole as the robot, in a
    separate program that runs mcem-jax ask/tell as subprocesses."""
    import subprocess

    pytest.importorskip("gymnasium")
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "robot_example.py"), "--robot",
                           "cartpole", "--session", str(tmp_path / "s"), "--iterations", "4"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(open(tmp_path / "s" / "metrics.csv")))
    assert len(rows) == 5
    returns = [float(r["explore_return"]) for r in rows[:-1]]
    assert returns[-1] > returns[0]                    # longer balancing after 4 iterations


OTHER = """
[env]
name = "synthetic"
noise = 0.003
[algo]
name = "NAME"
rollouts = 10
H = 30
sigma = 0.5
[train]
iterations = 4
seeds = 1
seed = 3
eval_steps = 30
"""


@pytest.mark.parametrize("name", ["reinforce", "cem", "power kl", pytest.param(
    "evosax:CMA_ES", marks=pytest.mark.slow), pytest.param("reps", marks=pytest.mark.slow)])
def test_other_methods_sessions_resume_exactly_and_take_negative_rewards(tmp_path, name):
    """Every method has a session: killed between ask and tell it resumes with the same
    numbers (evosax redraws its generation from the plan's saved key), and only EM without
    algo.kl_bound refuses a negative reward."""
    if name.startswith("evosax"):
        pytest.importorskip("evosax")
    # CEM with one elite and no noise would collapse s to 0 at once: three elites
    extra = {"cem": "\nelite = 3", "power kl": "\nkl_bound = 1.0"}.get(name, "")
    name = name.split()[0]
    (tmp_path / "o.toml").write_text(OTHER.replace('name = "NAME"', f'name = "{name}"{extra}'))
    whole = _drive(tmp_path / "a", tmp_path / "o.toml", 3, shift=-0.5)
    resumed = _drive(tmp_path / "b", tmp_path / "o.toml", 3, kill_after_ask=1, shift=-0.5)
    assert whole == resumed and len(whole.splitlines()) == 5
    thetas = [(r["theta_0"], r["theta_1"]) for r in csv.DictReader(whole.splitlines())]
    assert len(set(thetas)) == 4                 # it moved every iteration


def test_a_plan_without_asks_key_is_saved_and_reloaded(tmp_path):
    """``Plan.key`` is optional (a method of your own may leave it out): the state file then
    has no ``plan/key``, and the reopened session's plan has none either."""
    (tmp_path / "small.toml").write_text(SMALL)
    session = open_session(tmp_path / "s", tmp_path / "small.toml")
    plan = session.ask()
    session.pending = plan._replace(key=None)
    session.save()
    with np.load(tmp_path / "s" / "state.npz") as z:
        assert "plan/key" not in z.files and "plan/keys" in z.files
    again = open_session(tmp_path / "s").pending
    assert again.key is None
    np.testing.assert_array_equal(np.asarray(again.eps), np.asarray(plan.eps))
