"""Observation normalisation (mcem_jax/core/normalize.py, algo.normalize_obs): the running
statistics are the mean and variance of every counted observation told, the policy flies on
(x - mu) / sd wherever it flies (the update, the evaluation, a test set, an export, a plan),
tell(ask()) on the observations is the update, and the statistics are saved with the state."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_one_line_refusal, flown, trained_after_an_interrupt
from hypothesis import given, settings
from hypothesis import strategies as st

from mcem_jax.cli import main
from mcem_jax.core.base import Results
from mcem_jax.core.normalize import MIN_STD, Moments, Normalized, NormState, ObsNorm
from mcem_jax.experiments.config import ConfigError, load_runs

THETA0 = [-4.0, 2.0]


def _run(algo, **train):
    return load_runs({"env": {"name": "synthetic", "noise": 0.01},
                      "policy": {"theta0": THETA0}, "algo": algo,
                      "train": {"iterations": 2, "seeds": 1, **train}})[0]


def _made(algo):
    run = _run(algo)
    return run, run.method.make(run.env, run.policy, run.config)


def _moments(x, shift):
    d = x - shift
    return Moments(jnp.asarray(float(len(x))), jnp.asarray(d.sum(0)), jnp.asarray((d * d).sum(0)),
                   jnp.asarray(shift))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=5), st.integers(0, 10 ** 6))
def test_merged_batches_are_the_mean_and_variance_of_all(sizes, seed):
    rng = np.random.default_rng(seed)
    batches = [rng.normal(3.0, 2.0, size=(n, 3)) * [1, 10, 0.1] for n in sizes]
    norm = ObsNorm.empty(3)                      # float32, as the engine runs
    for x in batches:                            # each batch shifted by the mean so far
        norm = norm.merge(_moments(x, np.asarray(norm.mean)))
    every = np.concatenate(batches)
    np.testing.assert_allclose(float(norm.count), len(every))
    np.testing.assert_allclose(np.asarray(norm.mean), every.mean(0), rtol=2e-6, atol=1e-6)
    if len(every) >= 2:
        np.testing.assert_allclose(np.asarray(norm.std()), every.std(0, ddof=1), rtol=1e-4)


def test_identity_before_data_and_a_constant_entry_is_fed_as_zero():
    shift, scale = ObsNorm.empty(2).shift_scale()
    assert np.all(np.asarray(shift) == 0) and np.all(np.asarray(scale) == 1)
    x = np.stack([np.arange(5.0), np.full(5, 7.0)], 1)
    norm = ObsNorm.empty(2).merge(_moments(x, np.zeros(2)))
    shift, scale = norm.shift_scale()
    np.testing.assert_allclose(np.asarray(scale), [1 / np.std(np.arange(5.0), ddof=1), 0.0],
                               rtol=1e-6)
    assert float(norm.std()[1]) < MIN_STD
    empty = norm.merge(Moments(jnp.zeros(()), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2)))
    np.testing.assert_array_equal(np.asarray(empty.mean), np.asarray(norm.mean))


def test_the_policy_flies_on_normalised_observations_and_records_the_raw_ones():
    run = _run({"name": "mcem", "rollouts": 4, "T_max": 15})
    theta = jnp.asarray(THETA0)
    keys = jax.random.split(jax.random.key(0), 4)
    horizons = jnp.full((4,), 14, jnp.int32)
    shift, scale = jnp.array([0.5, -0.2]), jnp.array([2.0, 0.25])
    _, plain = flown(run.env, run.policy, theta, jnp.zeros(2), horizons, keys,
                     run.hparams.env, T_max=15, explore=False, trajectory=True)
    _, normed = flown(run.env, run.policy, theta, jnp.zeros(2), horizons, keys,
                      Normalized(run.hparams.env, shift, scale), T_max=15, explore=False,
                      trajectory=True)
    np.testing.assert_array_equal(np.asarray(plain.obs[:, 0]), np.asarray(normed.obs[:, 0]))
    want = jax.vmap(jax.vmap(run.policy.apply, (None, 0)), (None, 0))(
        theta, (normed.obs - shift) * scale)
    np.testing.assert_allclose(np.asarray(normed.action), np.asarray(want), rtol=1e-6)
    assert not np.allclose(np.asarray(normed.action), np.asarray(plain.action))


def _flown(run, plan, state):
    _, traj = flown(run.env, run.policy, plan.theta, jnp.zeros_like(plan.theta),
                    plan.horizons, plan.keys, Normalized(run.hparams.env, *plan.norm),
                    T_max=int(plan.steps), eps=plan.eps, trajectory=True)
    return traj


@pytest.mark.parametrize("algo", [
    {"name": "ars", "rollouts": 8, "H": 30, "sigma": 0.3, "lr": 0.3},
    {"name": "mcem", "rollouts": 8, "T_max": 30, "rng_block": 0},
    pytest.param({"name": "power", "rollouts": 8, "H": 30, "reuse": 4, "elite": 4,
                  "rng_block": 0},
                 marks=pytest.mark.slow),
    pytest.param({"name": "cem", "rollouts": 8, "H": 30}, marks=pytest.mark.slow),
])
def test_tell_on_the_observations_is_the_update_and_learns_the_statistics(algo):
    run, alg = _made({**algo, "normalize_obs": True})
    plain_run = _run(algo)
    plain = plain_run.method.make(plain_run.env, plain_run.policy, plain_run.config)
    hp = run.hparams
    state = alg.init(jnp.asarray(THETA0))
    assert isinstance(state, NormState)
    update, ask, tell = jax.jit(alg.update), jax.jit(alg.ask), jax.jit(alg.tell)
    seen = []
    for i in range(3):
        key = jax.random.fold_in(jax.random.key(5), i)
        want, wm = update(state, key, hp)
        if i == 0:      # the identity normaliser: the method's own update, on its own stream
            first, _ = jax.jit(plain.update)(plain.init(jnp.asarray(THETA0)), key, hp)
            np.testing.assert_allclose(np.asarray(want.theta), np.asarray(first.theta),
                                       rtol=1e-5, atol=1e-6)
        plan = ask(state, key, hp)
        np.testing.assert_array_equal(np.asarray(plan.norm[0]), np.asarray(state.obs.mean))
        traj = _flown(run, plan, state)
        got, gm = tell(state, plan, Results(traj.reward, traj.mask, obs=traj.obs), hp)
        np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta), rtol=1e-5,
                                   atol=1e-6)
        np.testing.assert_allclose(float(got.obs.count), float(want.obs.count))
        np.testing.assert_allclose(np.asarray(got.obs.m2), np.asarray(want.obs.m2), rtol=1e-5)
        assert int(gm.env_steps) == int(wm.env_steps)
        seen.append(np.asarray(traj.obs)[np.asarray(traj.mask)])
        state = want
    every = np.concatenate(seen)                         # every counted step of every plan
    assert float(state.obs.count) == len(every)
    np.testing.assert_allclose(np.asarray(state.obs.mean), every.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(state.obs.std()), every.std(0, ddof=1), rtol=1e-3)
    with pytest.raises(ValueError, match="Results.obs"):
        jax.jit(alg.tell)(state, plan, Results(traj.reward, traj.mask), hp)


def test_a_line_search_flies_under_the_normaliser_and_counts_its_rollouts():
    run, alg = _made({"name": "mcem", "rollouts": 8, "T_max": 20, "normalize_obs": True,
                      "line_search": "batch", "ls_rollouts": 2, "ls_max": 3})
    state = alg.init(jnp.asarray(THETA0))
    for i in range(2):
        state, m = jax.jit(alg.update)(state, jax.random.fold_in(jax.random.key(1), i),
                                       run.hparams)
    assert int(m.rollouts) == 8 + 4 * 2 and int(m.extra["ls_rollouts"]) == 8
    line = alg.ask_line(state, state, jax.random.key(2), run.hparams)
    np.testing.assert_array_equal(np.asarray(line.norm[1]),
                                  np.asarray(state.obs.shift_scale()[1]))


def test_the_key_is_checked_and_kept_in_the_resolved_config(tmp_path, capsys):
    assert_one_line_refusal({"env": {"name": "synthetic"},
                             "algo": {"name": "ars", "normalize_obs": "yes"}},
                            "algo.normalize_obs must be true or false", tmp_path, capsys)
    run = _run({"name": "ars", "normalize_obs": True})
    assert run.resolved["algo"]["normalize_obs"] is True
    assert "normalize_obs" not in _run({"name": "ars"}).resolved["algo"]


def test_a_normalised_run_saves_exports_and_tests_its_normaliser(tmp_path):
    from mcem_jax.experiments.numpy_controller import load
    from mcem_jax.experiments.testset import fly_run

    cfg = tmp_path / "run.toml"
    cfg.write_text('[env]\nname = "synthetic"\nnoise = 0.01\n[policy]\ntheta0 = [-4.0, 2.0]\n'
                   '[algo]\nname = "ars"\nrollouts = 8\nH = 40\nsigma = 0.3\nlr = 0.3\n'
                   'normalize_obs = true\n[train]\niterations = 4\nseeds = 2\neval_steps = 40\n')
    out = tmp_path / "out"
    assert main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    norms = json.loads((out / "normalizer.json").read_text())["main"]
    assert sorted(norms) == ["0", "1"] and len(norms["0"]["shift"]) == 2
    assert norms["0"]["shift"] != norms["1"]["shift"]            # each seed its own
    assert main(["export", str(out)]) == 0
    ctrl = load(out / "export", seed=1)
    np.testing.assert_allclose(ctrl.obs_shift, norms["1"]["shift"])
    run = load_runs(out / "config.toml")[0]
    obs = np.array([[0.3, -1.2], [2.0, 0.5]])
    theta = ctrl.theta
    z = (obs - np.asarray(norms["1"]["shift"])) * np.asarray(norms["1"]["scale"])
    np.testing.assert_allclose(ctrl.output(obs), np.asarray(jax.vmap(run.policy.apply, (None, 0))(
        jnp.asarray(theta, jnp.float32), jnp.asarray(z, jnp.float32))), rtol=1e-5, atol=1e-6)
    # the test set flies each seed's controller with its normaliser (without it, other numbers)
    from mcem_jax.experiments.export import read_run
    from mcem_jax.experiments.testset import fly_controllers

    models = tmp_path / "models.csv"
    models.write_text("noise\n0.01\n")
    tested = fly_run(out, models, episodes=3)[0]
    assert tested.score.shape == (2, 1, 3)
    run, thetas = read_run(out)[0]
    bare = fly_controllers(run, thetas, models, episodes=3)
    assert not np.allclose(bare.score, tested.score)
    # a run without the normaliser ignores a normalizer.json left in its folder (rerun there
    # with --overwrite): its controllers fly and export bare
    plain = tmp_path / "plain"
    cfg.write_text(cfg.read_text().replace("normalize_obs = true\n", ""))
    assert main(["run", str(cfg), "--out", str(plain), "--quiet"]) == 0
    assert not (plain / "normalizer.json").exists()
    (plain / "normalizer.json").write_text((out / "normalizer.json").read_text())
    assert main(["export", str(plain)]) == 0
    assert "obs_shift" not in (plain / "export" / "controllers.json").read_text()
    (out / "normalizer.json").unlink()
    with pytest.raises(ConfigError, match="normalizer.json is missing"):
        fly_run(out, models, episodes=3)
    assert main(["test", str(out), "--models", str(models)]) == 2


@pytest.mark.parametrize("config", ["synthetic", pytest.param("gymnasium",
                                                                   marks=pytest.mark.slow)])
def test_the_statistics_are_checkpointed_and_a_resumed_run_is_the_same(tmp_path, config):
    """Interrupted at iteration 2 and trained again from the checkpoint: the uninterrupted
    run's parameters and normaliser (compiled, and gymnasium's host loop)."""
    from mcem_jax.training.loop import train

    if config == "gymnasium":
        pytest.importorskip("gymnasium")
        run = load_runs({"env": {"name": "gymnasium:CartPole-v1"},
                         "algo": {"name": "ars", "rollouts": 4, "H": 30, "normalize_obs": True},
                         "train": {"iterations": 4, "seeds": 2, "eval_rollouts": 2,
                                   "eval_steps": 30}})[0]
    else:
        run = _run({"name": "ars", "rollouts": 8, "H": 30, "normalize_obs": True},
                   iterations=4, seeds=2)
    whole = train(run, progress=False)
    assert whole["obs_shift"].shape == (2, run.env.obs_size)
    resumed, left = trained_after_an_interrupt(run, tmp_path)
    assert left
    for key in ("eval_return", "theta", "obs_shift", "obs_scale"):
        np.testing.assert_array_equal(resumed[key], whole[key], err_msg=key)


def test_a_session_plans_with_the_normaliser_and_needs_the_observations(tmp_path, capsys):
    """``mcem-jax ask`` writes obs_shift/obs_scale; a results file without ``obs`` is one
    line with exit code 2; with them the session learns the statistics."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('[env]\nname = "synthetic"\n[algo]\nname = "ars"\nrollouts = 4\nH = 5\n'
                   'normalize_obs = true\n')
    folder = tmp_path / "s"
    assert main(["ask", str(folder), "--config", str(cfg)]) == 0
    plan = json.loads((folder / "plan.json").read_text())
    assert plan["obs_shift"] == [0.0, 0.0] and plan["obs_scale"] == [1.0, 1.0]
    rewards = [[0.5] * (h + 1) for h in plan["horizons"]]
    res = tmp_path / "r.json"
    res.write_text(json.dumps(dict(iteration=0, rewards=rewards)))
    capsys.readouterr()
    assert main(["tell", str(folder), str(res)]) == 2
    err = capsys.readouterr().err.strip()
    assert "results.obs is missing" in err and len(err.splitlines()) == 1
    obs = [[[1.0 + t, -2.0 * t] for t in range(h + 1)] for h in plan["horizons"]]
    res.write_text(json.dumps(dict(iteration=0, rewards=rewards, obs=obs)))
    assert main(["tell", str(folder), str(res)]) == 0
    assert main(["ask", str(folder)]) == 0
    every = np.concatenate([np.asarray(o) for o in obs])
    plan = json.loads((folder / "plan.json").read_text())
    np.testing.assert_allclose(plan["obs_shift"], every.mean(0), rtol=1e-6)
    np.testing.assert_allclose(plan["obs_scale"], 1 / every.std(0, ddof=1), rtol=1e-5)


def test_the_api_pages_example_runs_as_written(capsys):
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "api.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "flown_params" in b)
    scope = {}
    exec(compile(block, "api.md", "exec"), scope)
    assert float(scope["state"].obs.count) > 0 and np.isfinite(float(scope["value"]))


@pytest.mark.parametrize("command", ["landscape", "flights"])
def test_commands_that_fly_bare_parameters_refuse_a_normalising_config(tmp_path, capsys,
                                                                       command):
    cfg = tmp_path / "n.toml"
    cfg.write_text('[env]\nname = "synthetic"\n[algo]\nname = "ars"\nnormalize_obs = true\n'
                   '[landscape]\nx = [-1.0, 1.0]\ny = [-1.0, 1.0]\n')
    capsys.readouterr()
    assert main([command, str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "algo.normalize_obs is on" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()
