"""Training: reproducible seeds, learning, and clear handling of bad environment data."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import COUNT_ENV, CountParams

from mcem_jax.core.policies import linear
from mcem_jax.experiments.config import load_runs
from mcem_jax.methods.em import EMConfig, EMHParams, make_em
from mcem_jax.training.loop import TrainingError, train


def small(**algo):
    return {"env": {"name": "synthetic", "noise": 0.003},
            "algo": {"rollouts": 30, "T_max": 60, **algo},
            "train": {"iterations": 12, "seeds": 3, "eval_rollouts": 5, "eval_steps": 60}}


@pytest.mark.slow
def test_seeded_runs_are_bitwise_reproducible():
    run = load_runs(small())[0]
    a, b = train(run, progress=False), train(run, progress=False)
    for key in ("eval_return", "theta", "env_steps", "explore_return"):
        np.testing.assert_array_equal(a[key], b[key])
    # a seed's numbers do not depend on the seeds run beside it, up to float32 rounding
    # (XLA may order a reduction differently for another batch size)
    alone = train(dataclasses.replace(run, seed=2, seeds=1), progress=False)
    np.testing.assert_allclose(alone["theta"][0], a["theta"][2], rtol=1e-4, atol=1e-5)
    # and different seeds differ
    assert not np.array_equal(a["theta"][0], a["theta"][1])


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mcem", "power"])
def test_learning_improves_the_deterministic_policy(algo):
    # 25 iterations: after 12 a seed's return still varies by a factor of 2 with the random
    # stream (one of the hash stream's seeds was at 11), after 25 every seed of both streams
    # is past 26
    cfg = small(name=algo, H=60)
    cfg["train"]["iterations"] = 25
    res = train(load_runs(cfg)[0], progress=False)
    y = res["eval_return"]
    assert y[:, 0].max() < 1.0           # from theta = 0 the policy earns nothing
    assert y[:, -1].min() > 20.0         # every seed learned
    assert res["rollouts"][0, -1] == 25 * 30
    assert np.all(np.diff(res["env_steps"], axis=1) > 0)


def make_count_run(params, on_nonfinite="error"):
    run = load_runs(small())[0]
    return dataclasses.replace(run, env=COUNT_ENV, policy=linear(2), on_nonfinite=on_nonfinite,
                               hparams=run.hparams._replace(env=params), iterations=3)


@pytest.mark.slow
def test_negative_rewards_are_a_clear_error():
    with pytest.raises(TrainingError, match="negative reward.*needs them >= 0"):
        train(make_count_run(CountParams(offset=-5.0)), progress=False)


@pytest.mark.slow
def test_negative_rewards_leave_theta_unchanged_in_the_bare_update():
    alg = make_em(COUNT_ENV, linear(2), EMConfig(rollouts=8, T_max=10))
    state, metrics = jax.jit(alg.update)(alg.init(jnp.ones(2)), jax.random.key(0),
                                EMHParams(0.9, 0.99, jnp.ones(2), CountParams(offset=-5.0)))
    assert bool(metrics["negative_reward"])
    np.testing.assert_array_equal(np.asarray(state.theta), np.ones(2))


@pytest.mark.slow
def test_nan_from_the_environment_is_an_error_or_dropped():
    nan_env = CountParams(bad_after=3, bad_value=float("nan"))
    with pytest.raises(TrainingError, match="NaN or inf"):
        train(make_count_run(nan_env), progress=False)
    # drop: the rollouts that reach the NaN steps are left out; short ones remain to learn from
    late_nan = CountParams(bad_after=20, bad_value=float("nan"))
    res = train(make_count_run(late_nan, on_nonfinite="drop"), progress=False)
    assert np.all(np.isfinite(res["theta"])) and not np.allclose(res["theta"][:, -1], 0.0)
    # with none left in an iteration, drop is an error (tests/test_outputs.py too)
    with pytest.raises(TrainingError, match="none was left to learn from"):
        train(make_count_run(CountParams(bad_after=0, bad_value=float("nan")),
                             on_nonfinite="drop"), progress=False)


@pytest.mark.slow
def test_train_batch_equals_each_run_alone_and_refuses_static_differences():
    """Runs that differ only in traced values share one compiled program (a vmap over runs)."""
    import pytest

    from mcem_jax.experiments.config import load_runs
    from mcem_jax.training.loop import train_batch

    base = {"env": {"name": "synthetic"}, "algo": {"rollouts": 8, "T_max": 30, "elite": 3,
                                                  "line_search": "sequential", "ls_rollouts": 2,
                                                  "ls_max": 3},
            "train": {"iterations": 3, "seeds": 2, "eval_steps": 30}}
    runs = [load_runs(base, [f"algo.gamma={g}", f"env.noise={n}", f"policy.theta0={t}"])[0]
            for g, n, t in [(0.95, 0.003, "[0.0, 0.0]"), (0.85, 0.03, "[-2.0, 1.0]"),
                            (0.9, 0.01, "[-1.0, 2.0]")]]
    together = train_batch(runs, progress=False)
    for run, res in zip(runs, together):
        alone = train(run, progress=False)
        for key in ("eval_return", "theta", "explore_return"):
            np.testing.assert_allclose(res[key], alone[key], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(res["rollouts"], alone["rollouts"])
    assert not np.allclose(together[0]["theta"], together[1]["theta"])
    other = load_runs(base, ["algo.rollouts=9"])[0]
    with pytest.raises(ValueError, match="static settings.*config"):
        train_batch([runs[0], other], progress=False)


@pytest.mark.slow
def test_train_grouped_makes_the_fewest_programs():
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.training.loop import train_grouped

    base = {"env": {"name": "synthetic"}, "algo": {"rollouts": 6, "T_max": 20, "H": 20},
            "train": {"iterations": 2, "seeds": 1, "eval_steps": 20}}
    runs = [load_runs(base, [f"algo.name=\"{a}\"", f"env.noise={n}"])[0]
            for a in ("mcem", "power") for n in (0.003, 0.03)]
    results, programs = train_grouped(runs, progress=False)
    assert programs == 2
    for run, res in zip(runs, results):
        np.testing.assert_allclose(res["theta"], train(run, progress=False)["theta"], rtol=1e-5)


@pytest.mark.slow
def test_iterations_in_chunks_on_the_device_give_the_numbers_of_one_at_a_time(monkeypatch):
    """Several iterations per dispatch (a fori_loop on the device) are the same numbers as one
    per dispatch, with line search, reuse and elite; each iteration's metrics are checked in
    order, with their own iteration number (so an error names the iteration it happened in)."""
    import sys

    T = sys.modules["mcem_jax.training.loop"]
    cfg = small(line_search="sequential", ls_rollouts=4, reuse=3, elite=5, rollouts=16,
                T_max=30)
    cfg["train"].update(iterations=9, seeds=2, eval_steps=30)
    run = load_runs(cfg)[0]
    checked = []
    real_check = T._check
    monkeypatch.setattr(T, "_check",
                        lambda r, it, m: (checked.append((it, m)), real_check(r, it, m)))

    monkeypatch.setattr(T, "DISPATCH_SECONDS", 1e9)          # every chunk as long as it can be
    monkeypatch.setattr(T, "MAX_ITERATIONS_PER_DISPATCH", 4)  # 1, then 4, 4
    chunked, chunked_checks = train(run, progress=False), list(checked)
    checked.clear()
    monkeypatch.setattr(T, "MAX_ITERATIONS_PER_DISPATCH", 1)
    single = train(run, progress=False)
    assert [it for it, _ in chunked_checks] == list(range(9)) == [it for it, _ in checked]
    for (_, a), (_, b) in zip(chunked_checks, checked):
        np.testing.assert_array_equal(a["theta"], b["theta"])
    for k, v in single.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(chunked[k], v, err_msg=k)


@pytest.mark.slow
def test_a_chunk_of_iterations_is_one_iteration_repeated(monkeypatch):
    """The fast tier's version: plain MCEM, chunks of 3 against one at a time."""
    import sys

    T = sys.modules["mcem_jax.training.loop"]
    cfg = small(rollouts=8, T_max=20)
    cfg["train"].update(iterations=7, seeds=2, eval_steps=20, eval_rollouts=2)
    run = load_runs(cfg)[0]
    monkeypatch.setattr(T, "DISPATCH_SECONDS", 1e9)
    monkeypatch.setattr(T, "MAX_ITERATIONS_PER_DISPATCH", 3)
    chunked = train(run, progress=False)
    monkeypatch.setattr(T, "MAX_ITERATIONS_PER_DISPATCH", 1)
    single = train(run, progress=False)
    for k in ("theta", "eval_return", "explore_return", "env_steps", "rollouts"):
        np.testing.assert_array_equal(chunked[k], single[k], err_msg=k)


def test_the_final_evaluation_is_the_loops_own_program(monkeypatch):
    """theta_N is evaluated by one more pass of the training loop's program (its update
    discarded), not by a second program: the evaluation is traced once, and the last
    return is the evaluation of the final theta with iteration N's evaluation key."""
    import sys

    from mcem_jax.core.rollout import evaluate
    from mcem_jax.training.loop import seed_keys

    T = sys.modules["mcem_jax.training.program"]
    traced = []
    monkeypatch.setattr(T, "evaluate", lambda *a, **k: (traced.append(1), evaluate(*a, **k))[1])
    cfg = small(rollouts=8, T_max=20)
    cfg["train"].update(iterations=3, seeds=2, eval_steps=20, eval_rollouts=3)
    run = load_runs(cfg)[0]
    res = train(run, progress=False)
    assert len(traced) == 1
    for s, key in enumerate(seed_keys(run)):
        k_eval = jax.random.split(jax.random.fold_in(key, run.iterations))[0]
        direct = evaluate(run.env, run.policy, jnp.asarray(res["theta"][s, -1]), k_eval,
                          jax.tree.map(jnp.asarray, run.hparams.env), n=3, T=20)[0]
        np.testing.assert_allclose(res["eval_return"][s, -1], direct, rtol=1e-6)


def test_a_budget_of_environment_steps_holds_each_seed_where_it_spends_it(monkeypatch):
    """``train.env_steps`` (mcem_jax/training/budget.py): each seed trains until it has used the budget
    (MCEM's geometric horizons make the steps an iteration vary, so the seeds spend it at
    different iterations), then holds its theta and its return, whatever the dispatch sizes;
    before that its numbers are the unbudgeted run's, bit for bit."""
    import sys

    from helpers import assert_held, budget_between

    T = sys.modules["mcem_jax.training.loop"]
    cfg = small(rollouts=16, T_max=40, gamma=0.9, delta=0.96)
    cfg["policy"] = {"theta0": [-10.0, 3.0]}          # theta moves every iteration from here
    cfg["train"].update(iterations=40, seeds=2, eval_steps=20, eval_rollouts=2)
    full = train(load_runs(cfg)[0], progress=False)
    assert np.all(np.diff(full["theta"], axis=1) != 0)
    budget, c = budget_between(full)
    cfg["train"]["env_steps"] = budget
    run = load_runs(cfg)[0]
    assert run.resolved["train"]["env_steps"] == budget
    monkeypatch.setattr(T, "DISPATCH_SECONDS", 1e9)          # dispatches as long as allowed
    monkeypatch.setattr(T, "MAX_ITERATIONS_PER_DISPATCH", 16)
    got = train(run, progress=False)
    assert_held(got, full, budget, c)
    # a budget the iterations never reach: every iteration runs
    cfg["train"]["env_steps"] = int(full["env_steps"][:, -1].max()) + 1
    assert train(load_runs(cfg)[0], progress=False)["iteration"][-1] == 40


def test_a_budgeted_run_interrupted_resumes_to_the_same_held_seeds(monkeypatch, tmp_path):
    """Killed while some seeds hold and others train (a checkpoint after every iteration), the
    resumed run finds which seeds hold from the checkpointed rows and ends as one never
    interrupted."""
    import sys

    from helpers import assert_held, budget_between

    from mcem_jax.training.checkpoint import Checkpoints

    T = sys.modules["mcem_jax.training.loop"]
    cfg = small(rollouts=16, T_max=40, gamma=0.9, delta=0.96)
    cfg["policy"] = {"theta0": [-10.0, 3.0]}
    cfg["train"].update(iterations=40, seeds=2, eval_steps=20, eval_rollouts=2)
    full = train(load_runs(cfg)[0], progress=False)
    budget, c = budget_between(full, gap=2)
    cfg["train"]["env_steps"] = budget
    run = load_runs(cfg)[0]
    monkeypatch.setattr(T, "MAX_ITERATIONS_PER_DISPATCH", 1)
    calls = []

    def killed(*_):
        calls.append(1)
        if len(calls) == int(c.min()):    # a seed has spent the budget, the other trains
            raise KeyboardInterrupt
    monkeypatch.setattr(T.signals, "check", killed)
    with pytest.raises(KeyboardInterrupt):
        train(run, progress=False, checkpoint=Checkpoints(tmp_path, every=0.0))
    assert list(tmp_path.glob("*.it-*.npz"))
    calls.clear()
    monkeypatch.setattr(T.signals, "check", lambda *_: calls.append(1))
    got = train(run, progress=False, checkpoint=Checkpoints(tmp_path, every=0.0))
    assert len(calls) == int(c.max()) - int(c.min())          # resumed, not trained again
    assert_held(got, full, budget, c)


def test_a_budget_must_be_a_whole_number_of_steps():
    from mcem_jax.experiments.config import ConfigError

    cfg = small()
    cfg["train"]["env_steps"] = -5
    with pytest.raises(ConfigError, match="train.env_steps must be an integer >= 0"):
        load_runs(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("algo", [
    {"name": "mcem", "T_max": 30, "line_search": "sequential", "ls_rollouts": 3, "ls_max": 2,
     "ls_steps": 30},
    {"name": "power", "H": 25, "reuse": 2}, {"name": "reinforce", "H": 25},
    {"name": "enac", "H": 25}, {"name": "fd", "H": 25}, {"name": "cem", "H": 25},
    {"name": "ars", "H": 25}, {"name": "evosax:CMA_ES", "H": 25}])
def test_no_update_uses_more_steps_than_its_method_declares(algo):
    """``Method.steps`` bounds an update's counted environment steps: the budget stop
    (``train.within_budget``) relies on it to never run past the iteration that spends
    the budget."""
    cfg = {"env": {"name": "synthetic", "noise": 0.003},
           "algo": {"rollouts": 8, **algo},
           "train": {"iterations": 3, "seeds": 2, "eval_rollouts": 2, "eval_steps": 30}}
    run = load_runs(cfg)[0]
    used = np.diff(train(run, progress=False)["env_steps"], axis=1)
    assert used.min() > 0 and used.max() <= run.method.steps(run.config)
