"""Bad configs are clear errors naming the field, raised before anything compiles."""

from pathlib import Path

import pytest

from mcem_jax.experiments.config import ConfigError, load_runs

CONFIGS = sorted(Path(__file__).resolve().parents[1].joinpath("configs").glob("*.toml"))


def base(**sections):
    cfg = {"env": {"name": "synthetic"}, "algo": {"name": "mcem"}, "train": {"iterations": 2}}
    for sec, table in sections.items():
        cfg.setdefault(sec, {}).update(table)
    return cfg


@pytest.mark.parametrize("cfg, field", [
    (base(algo={"gamam": 0.9}), "algo.gamam"),                  # unknown key
    (base(env={"nosie": 0.01}), "env.nosie"),                    # unknown env parameter
    ({"agent": {}}, "agent"),                                    # unknown table
    (base(algo={"rollouts": "fifty"}), "algo.rollouts"),         # wrong type
    (base(algo={"rollouts": 50.5}), "algo.rollouts"),            # float for an int
    (base(algo={"gamma": True}), "algo.gamma"),                  # bool for a number
    (base(env={"noise": "high"}), "env.noise"),                  # wrong type in env
    (base(algo={"gamma": 0.99, "delta": 0.99}), "algo.gamma"),   # gamma >= delta
    (base(algo={"gamma": 0.995, "delta": 0.99}), "algo.gamma"),
    (base(algo={"delta": 1.01}), "algo.delta"),                  # delta > 1
    (base(algo={"sigma": 0.0}), "algo.sigma"),                   # non-positive sigma
    (base(algo={"sigma": [1.0, -1.0]}), "algo.sigma"),
    (base(algo={"sigma": [1.0, 1.0, 1.0]}), "algo.sigma"),       # wrong length
    (base(algo={"elite": 51, "rollouts": 50}), "algo.elite"),    # elite > rollouts
    (base(algo={"name": "ppo"}), "algo.name"),
    (base(env={"noise": -0.1}), "env.noise"),
    (base(env={"name": "moon"}), "env.name"),
    (base(train={"seeds": 0}), "train.seeds"),
    (base(algo={"line_search": "golden"}), "algo.line_search"),
    (base(algo={"ls_max": 0, "line_search": "batch"}), "algo.ls_max"),
    (base(algo={"ls_rollouts": 0}), "algo.ls_rollouts"),
    (base(algo={"reuse": -1}), "algo.reuse"),
    (base(algo={"elite": 56, "rollouts": 50, "reuse": 5}), "algo.elite"),  # > rollouts + reuse
    (base(algo={"variance": "adaptive"}), "algo.variance"),
    (base(algo={"rollout_axis": "middle"}), "algo.rollout_axis"),
    (base(algo={"sigma_band": [1.5, 2.0]}), "algo.sigma_band"),  # start outside the band
    (base(algo={"sigma_band": [0.5]}), "algo.sigma_band"),
    (base(algo={"sigma_decay": 0.0}), "algo.sigma_decay"),
    (base(policy={"theta0": [1.0]}), None),                      # broadcast: valid
])
def test_bad_config_names_the_field(cfg, field):
    if field is None:
        assert load_runs(cfg)[0].theta0.tolist() == [1.0, 1.0]
        return
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_runs(cfg)


def test_accelerations_reach_the_engine():
    run = load_runs(base(algo={"line_search": "batch", "ls_rollouts": 4, "ls_max": 3, "reuse": 7,
                               "elite": 55, "rollouts": 50, "variance": "adapt",
                               "sigma_band": [0.5, 2.0], "sigma_decay": 0.9}))[0]
    assert (run.config.line_search, run.config.ls_rollouts, run.config.ls_max, run.config.reuse, run.config.elite,
            run.config.variance) == ("batch", 4, 3, 7, 55, "adapt")
    assert run.config.resolved().ls_steps == 100           # 0: the algorithm's own T_max
    assert list(run.hparams.sigma_band) == [0.5, 2.0] and run.hparams.sigma_decay == 0.9


def test_unknown_key_suggests_the_right_one():
    with pytest.raises(ConfigError, match="did you mean 'gamma'"):
        load_runs(base(algo={"gamam": 0.9}))


def test_overrides_and_variants():
    cfg = base()
    cfg["variants"] = {"a": {"label": "A", "algo": {"gamma": 0.85}}, "b": {"algo": {"name": "power"}}}
    runs = load_runs(cfg, ["env.noise=0.03", "algo.rollouts=20"])
    assert [r.label for r in runs] == ["A", "b"]
    assert runs[0].hparams.gamma == 0.85 and runs[1].method.name == "power"
    assert all(r.hparams.env.noise == 0.03 and r.config.rollouts == 20 for r in runs)
    with pytest.raises(ConfigError, match="variant 'a'.*algo.gamma"):
        load_runs(cfg, ["algo.gamma=0.999"])
    fixed = load_runs(base(algo={"horizon": "fixed", "weights": "uniform"}))[0].config.resolved()
    assert (fixed.algo, fixed.horizon, fixed.weights) == ("mcem", "fixed", "uniform")
    with pytest.raises(ConfigError, match="algo.horizon"):
        load_runs(base(algo={"horizon": "random"}))
    with pytest.raises(ConfigError, match="section.key=value"):
        load_runs(base(), ["gamma"])


def test_malformed_toml_is_a_clear_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[algo\nname = 'mcem'")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_runs(p)
    with pytest.raises(ConfigError, match="not found"):
        load_runs(tmp_path / "missing.toml")


@pytest.mark.slow
@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_are_valid(path):
    runs = load_runs(path)
    assert runs and all(r.iterations > 0 for r in runs)


# --- defaults from the environment (Env.episode_length) ------------------------------------

def test_an_environment_s_episode_length_is_the_default_of_eval_steps_and_horizons():
    from mcem_jax.experiments.config import load_runs

    cart = load_runs({"env": {"name": "gymnasium:CartPole-v1"}, "algo": {"name": "power"}})[0]
    assert (cart.eval_steps, cart.config.H) == (500, 500)        # gymnasium's TimeLimit
    assert set(cart.from_env) == {"train.eval_steps", "algo.H"}
    heli = load_runs({"env": {"name": "helicopter"}, "algo": {"name": "mcem"}})[0]
    assert (heli.eval_steps, heli.config.T_max) == (6000, 6000)
    given = load_runs({"env": {"name": "gymnasium:CartPole-v1"},
                       "algo": {"name": "power", "H": 50}, "train": {"eval_steps": 20}})[0]
    assert (given.eval_steps, given.config.H, given.from_env) == (20, 50, ())


def test_an_environment_without_an_episode_length_keeps_the_old_defaults():
    import dataclasses

    from helpers import QUAD_ENV

    from mcem_jax.core.policies import linear
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.methods.em import EMConfig, EMHParams
    from mcem_jax.training.run import make_run

    assert QUAD_ENV.episode_length is None
    run = load_runs({"env": {"name": QUAD_ENV.name}, "policy": {"name": "linear"}})[0]
    assert (run.eval_steps, run.config.T_max, run.from_env) == (100, 100, ())
    env = dataclasses.replace(QUAD_ENV, episode_length=37)
    hp = EMHParams(gamma=0.9, delta=0.95, sigma=1.0, env=env.default_params())
    made = make_run(env, linear(env.obs_size), EMConfig(rollouts=4, T_max=5), hp, seeds=1)
    assert made.eval_steps == 37
    with pytest.raises(ValueError, match="episode_length"):
        dataclasses.replace(QUAD_ENV, episode_length=0)


def test_a_gymnasium_config_without_evaluation_keys_evaluates_the_whole_episode(tmp_path):
    """CartPole's 500 steps, not 100: a balancing controller reports 500, and config.toml says
    which values the environment gave."""
    import tomllib

    from mcem_jax.cli import main

    cfg = tmp_path / "cart.toml"
    cfg.write_text('[env]\nname = "gymnasium:CartPole-v1"\n[policy]\nname = "linear"\n'
                   'theta0 = [0.0, 0.0, 10.0, 1.0]\n[algo]\nname = "power"\nrollouts = 2\n'
                   '[train]\niterations = 0\nseeds = 1\neval_rollouts = 2\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    rows = (tmp_path / "out" / "metrics.csv").read_text().splitlines()
    assert rows[1].split(",")[5] == "500"
    table = tomllib.loads((tmp_path / "out" / "config.toml").read_text())["variants"]["main"]
    assert table["train"]["eval_steps"] == 500 and table["algo"]["H"] == 500
    assert set(table["from_env"]) == {"train.eval_steps", "algo.H"}


@pytest.mark.slow
def test_a_brax_config_without_evaluation_keys_takes_brax_s_episode_length():
    from mcem_jax.experiments.config import load_runs

    run = load_runs({"env": {"name": "brax:inverted_pendulum"}, "policy": {"name": "linear"},
                     "algo": {"name": "power"}})[0]
    assert (run.eval_steps, run.config.H) == (1000, 1000)
    assert set(run.from_env) == {"train.eval_steps", "algo.H"}
