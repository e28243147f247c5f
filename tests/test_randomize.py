"""Models drawn per rollout ([env.randomize], mcem_jax/core/randomize.py): per rollout and
reproducible from its key, carried by ask's plan, one compiled program for a sweep over a
bound, tell(ask) = update with them on, the nominal model's numbers untouched, and every bad
entry one line with exit code 2."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flown

from mcem_jax.cli import main
from mcem_jax.core.base import Results
from mcem_jax.core.environment import Env, ParamError
from mcem_jax.core.policies import linear
from mcem_jax.core.randomize import Randomized, model_key, models, nominal, parse
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.training.loop import train, train_grouped


class GainParams(NamedTuple):
    gain: float = 1.0       # every step earns exp(-gain): a rollout's return shows its model
    steps: int = 3
    on: bool = True


def _check(p):
    if not float(np.asarray(p.gain)) >= 0:
        raise ParamError(f"env.gain must be >= 0, got {p.gain}")


GAIN = Env(name="gain", reset=lambda k, p: (jnp.zeros(()), jnp.zeros(1)),
           step=lambda s, a, k, p: (s + 1, jnp.zeros(1), jnp.exp(-p.gain) * p.on,
                                    jnp.zeros((), bool)),
           params_type=GainParams, obs_size=1, action_size=1, check_params=_check)

SYNTH = """
[env]
name = "synthetic"
noise = 0.01
[env.randomize]
noise = { uniform = [0.0, 0.05] }
start_noise = { normal = [0.01, 0.005], bounds = [0.0, 0.03] }
x1_start = { choice = [0.8, 1.0, 1.2] }
[policy]
theta0 = [-4.0, 2.0]
[algo]
name = "mcem"
rollouts = 12
T_max = 40
[train]
iterations = 2
seeds = 2
eval_rollouts = 3
eval_steps = 40
"""


def test_each_rollout_draws_its_own_model_from_its_key():
    params = parse({"gain": {"uniform": [0.0, 2.0]}}, GAIN, GAIN.default_params())
    keys = jax.random.split(jax.random.key(0), 64)
    pol = linear(1)
    run = jax.jit(lambda k: flown(GAIN, pol, jnp.zeros(1), jnp.zeros(1),
                                  jnp.full((64,), 9, jnp.int32), k, params, T_max=10)[0])
    got = np.asarray(run(keys).ret[:, 0])
    drawn = np.asarray(models(keys, params).gain)
    np.testing.assert_allclose(got, 10 * np.exp(-drawn), rtol=1e-5)    # the rollout's own model
    assert drawn.min() >= 0 and drawn.max() <= 2 and np.std(drawn) > 0.4
    np.testing.assert_array_equal(np.asarray(run(keys).ret), np.asarray(run(keys).ret))
    # a model's key is not any of the rollout's other keys: the nominal model's numbers stay
    assert not np.array_equal(np.asarray(jax.random.key_data(model_key(keys[0]))),
                              np.asarray(jax.random.key_data(keys[0])))


def test_every_distribution_stays_in_its_range_and_casts_to_the_field():
    params = parse({"gain": {"loguniform": [0.5, 2.0]}, "steps": {"choice": [2, 7]},
                    "on": {"choice": [False, True]}}, GAIN, GAIN.default_params())
    drawn = models(jax.random.split(jax.random.key(3), 400), params)
    g = np.asarray(drawn.gain)
    assert g.min() >= 0.5 and g.max() <= 2.0
    assert abs(np.mean(np.log(g)) - 0.0) < 0.1                     # log-uniform about log 1
    assert set(np.asarray(drawn.steps).tolist()) == {2, 7} and drawn.steps.dtype == jnp.int32
    assert drawn.on.dtype == jnp.bool_ and 0.3 < np.mean(np.asarray(drawn.on)) < 0.7
    normal = parse({"gain": {"normal": [1.0, 0.5], "bounds": [0.8, 1.1]}}, GAIN,
                   GAIN.default_params())
    n = np.asarray(models(jax.random.split(jax.random.key(4), 400), normal).gain)
    assert n.min() >= 0.8 and n.max() <= 1.1


def test_the_plan_carries_the_models_and_tell_on_the_updates_rollouts_is_the_update(tmp_path):
    (tmp_path / "r.toml").write_text(SYNTH)
    run = load_runs(tmp_path / "r.toml")[0]
    assert isinstance(run.hparams.env, Randomized)
    alg = run.method.make(run.env, run.policy, run.config)
    hp = jax.tree.map(jnp.asarray, run.hparams)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    cfg = run.config.resolved()
    for i in range(2):
        key = jax.random.key(i)
        plan = jax.jit(alg.ask)(state, key, hp)
        x1 = np.asarray(plan.models.x1_start)
        assert x1.shape == (12,) and len(set(x1.tolist())) > 1
        assert np.all(np.min(np.abs(x1[:, None] - np.array([0.8, 1.0, 1.2])), 1) < 1e-6)
        sigma = hp.sigma * state.sigma_scale
        _, traj = flown(run.env, run.policy, state.theta, sigma, plan.horizons, plan.keys,
                        hp.env, T_max=cfg.T_max, rng_block=cfg.rng_block, trajectory=True)
        np.testing.assert_allclose(np.asarray(traj.obs[:, 0, 0]), x1, atol=0.2)
        told, _ = jax.jit(alg.tell)(state, plan, Results(traj.reward, traj.mask), hp)
        new, _ = jax.jit(alg.update)(state, key, hp)
        np.testing.assert_allclose(np.asarray(told.theta), np.asarray(new.theta), rtol=1e-5,
                                   atol=1e-6)
        state = new


def test_evaluation_is_on_the_nominal_model_unless_asked(tmp_path):
    cfg = tmp_path / "r.toml"
    cfg.write_text(SYNTH)
    plain = tmp_path / "p.toml"
    plain.write_text(SYNTH.split("[env.randomize]")[0] + "[policy]" + SYNTH.split("[policy]")[1])
    drawn, nominal_run = train(load_runs(cfg)[0], progress=False), train(
        load_runs(plain)[0], progress=False)
    # iteration 0 evaluates theta_0 on the nominal model with the same keys: the same numbers
    np.testing.assert_array_equal(drawn["eval_return"][:, 0], nominal_run["eval_return"][:, 0])
    assert not np.array_equal(drawn["theta"][:, -1], nominal_run["theta"][:, -1])
    other = train(load_runs(cfg, ["train.eval_randomized=true"])[0], progress=False)
    assert not np.array_equal(other["eval_return"][:, 0], drawn["eval_return"][:, 0])


def test_a_sweep_over_a_bound_is_one_compiled_program(tmp_path):
    cfg = tmp_path / "r.toml"
    cfg.write_text(SYNTH)
    runs = [load_runs(cfg, [f"env.randomize.noise.uniform=[0.0, {hi}]"])[0]
            for hi in (0.02, 0.05, 0.1)]
    results, programs = train_grouped(runs, progress=False)
    assert programs == 1
    assert len({r["theta"][:, -1].tobytes() for r in results}) == 3
    # another kind is another program
    other = load_runs(cfg, ["env.randomize.noise={ loguniform = [0.001, 0.05] }"])[0]
    assert train_grouped([runs[0], other], progress=False)[1] == 2


def test_the_sweep_command_over_a_bound_is_one_program(tmp_path, capsys):
    cfg = tmp_path / "r.toml"
    cfg.write_text(SYNTH)
    assert main(["sweep", str(cfg), "--grid", "env.randomize.noise.uniform=[0.0, 0.02],[0.0, 0.05]",
                 "--out", str(tmp_path / "s"), "--quiet", "--set", "train.iterations=1"]) == 0
    assert "1 compiled program(s)" in capsys.readouterr().out


def test_the_resolved_config_keeps_the_distributions_and_reloads(tmp_path):
    cfg = tmp_path / "r.toml"
    cfg.write_text(SYNTH)
    run = load_runs(cfg)[0]
    table = run.resolved["env"]["randomize"]
    assert table["start_noise"] == {"normal": [0.01, 0.005], "bounds": [0.0, 0.03]}
    again = load_runs({**run.resolved, "env": dict(run.resolved["env"])})[0]
    assert nominal(again.hparams.env) == nominal(run.hparams.env)
    assert again.hparams.env.dists.keys() == run.hparams.env.dists.keys()


@pytest.mark.parametrize("entry, message", [
    ("nosie = { uniform = [0.0, 0.1] }", "has no parameter 'nosie'"),
    ("noise = { uniform = [-0.1, 0.1] }", "reaches -0.1, outside the parameter's valid range"),
    ("noise = { uniform = [0.1, 0.0] }", "lo < hi"),
    ("noise = { gaussian = [0.0, 0.1] }", "must give one of"),
    ("noise = { normal = [0.01, 0.01] }", "a normal needs bounds"),
    ("noise = { loguniform = [0.0, 0.1] }", "needs lo > 0"),
    ("noise = { uniform = [0.0] }", "a list of 2 finite numbers"),
    ("noise = 0.1", "must be an inline table"),
    ("sparse = { uniform = [0.0, 1.0] }", "a boolean parameter takes choice"),
    ("sparse = { choice = [1, 2] }", "a list of true/false"),
])
def test_bad_entries_are_one_line_and_exit_2(tmp_path, capsys, entry, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(SYNTH.split("[env.randomize]")[0] + "[env.randomize]\n" + entry
                   + "\n[policy]" + SYNTH.split("[policy]")[1])
    with pytest.raises(ConfigError, match=message):
        load_runs(cfg)
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message.split("'")[0].split(",")[0] in err[0]


def test_integer_fields_take_integer_choices_only_and_outside_envs_refuse():
    with pytest.raises(ValueError, match="an integer parameter takes choice"):
        parse({"steps": {"uniform": [1.0, 3.0]}}, GAIN, GAIN.default_params())
    with pytest.raises(ValueError, match="a list of integers"):
        parse({"steps": {"choice": [1.5, 3.0]}}, GAIN, GAIN.default_params())
    outside = Env(name="outside", reset=GAIN.reset, step=GAIN.step, params_type=GainParams,
                  obs_size=1, action_size=1, external=object())
    with pytest.raises(ValueError, match="runs outside JAX"):
        parse({"gain": {"uniform": [0.0, 1.0]}}, outside, GainParams())


def test_a_sessions_plan_names_each_rollouts_model(tmp_path):
    import json

    from mcem_jax.experiments.session import open_session

    cfg = tmp_path / "r.toml"
    cfg.write_text(SYNTH)
    session = open_session(tmp_path / "s", cfg)
    plan = session.ask()
    written = json.loads((tmp_path / "s" / "plan.json").read_text())
    assert sorted(written["models"]) == ["noise", "start_noise", "x1_start"]
    np.testing.assert_allclose(written["models"]["noise"], np.asarray(plan.models.noise))
    assert len(written["models"]["x1_start"]) == 12
    again = open_session(tmp_path / "s")            # the pending plan's models survive a reload
    np.testing.assert_array_equal(np.asarray(again.pending.models.noise),
                                  np.asarray(plan.models.noise))


@pytest.mark.parametrize("name, message", [
    ("brax:inverted_pendulum", "keeps its parameters to itself: none is traced"),
    ("gymnasium:CartPole-v1", "runs outside JAX"),
])
def test_environments_without_traced_parameters_refuse_in_one_line(name, message):
    pytest.importorskip(name.split(":")[0])
    with pytest.raises(ConfigError, match=message):
        load_runs({"env": {"name": name, "randomize": {"mass": {"uniform": [1.0, 2.0]}}},
                   "algo": {"name": "power", "rollouts": 4, "H": 10}})
