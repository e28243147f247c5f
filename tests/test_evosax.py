"""evosax's strategies through the method contract (``algo.name = "evosax:NAME"``): the
commands run them, a sweep over a strategy's parameter is one program, the state keeps its
types, and the project's CEM is checked against SimpleES configured as CEM."""

import csv
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.cli import main
from mcem_jax.core.base import get_method
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.experiments.sweep import expand, parse_grid
from mcem_jax.methods.baselines.cem import refit
from mcem_jax.training.loop import train, train_grouped

pytest.importorskip("evosax")


def quad(name, iterations=25, **algo):
    """The quadratic bandit of tests/helpers.py: J(theta) = H / (1 + (theta - 3.3)^2)."""
    return {"env": {"name": "quad"}, "policy": {"theta0": [0.0]},
            "algo": {"name": name, "rollouts": 20, "H": 5, "sigma": 2.0, **algo},
            "train": {"iterations": iterations, "seeds": 3, "eval_rollouts": 1,
                      "eval_steps": 5}}


@pytest.mark.slow
@pytest.mark.parametrize("name, opts", [("evosax:CMA_ES", {}), ("evosax:SNES", {}),
                                        ("evosax:Open_ES", {"lr": 2.0}),
                                        ("cem", {"cem_alpha": 0.7})])
def test_strategies_find_the_known_optimum(name, opts):
    res = train(load_runs(quad(name, iterations=40, **opts))[0], progress=False)
    theta = res["theta"][:, -1, 0]
    np.testing.assert_allclose(theta, 3.3, atol=0.1)
    assert np.all(res["eval_return"][:, -1] > 0.95 * 5)


@pytest.mark.slow
def test_run_from_the_default_config(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "configs/synthetic.toml", "--set", 'algo.name="evosax:CMA_ES"',
                 "--set", "train.iterations=8", "--seeds", "2", "--out", str(out),
                 "--quiet"]) == 0
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    last = [float(r["eval_return"]) for r in rows if r["iteration"] == "8"]
    first = [float(r["eval_return"]) for r in rows if r["iteration"] == "0"]
    assert len(last) == 2 and min(last) > max(first)
    assert rows[-1]["rollouts"] == str(8 * 50)
    assert "[evosax:CMA_ES]" in (out / "config.toml").read_text() or \
        'name = "evosax:CMA_ES"' in (out / "config.toml").read_text()


@pytest.mark.slow
def test_a_sweep_over_a_strategy_parameter_is_one_program(monkeypatch):
    train_mod = importlib.import_module("mcem_jax.training.program")
    traces, real = [], train_mod.make_step

    def counting(run):
        alg, step = real(run)

        def traced(*a):
            traces.append(run.method.name)
            return step(*a)
        return alg, traced

    monkeypatch.setattr(train_mod, "make_step", counting)
    runs = [r for _, r in expand(quad("evosax:CMA_ES", iterations=6),
                                 parse_grid(["algo.c_std=0.2,0.5", "algo.sigma=0.5,2.0"]))]
    results, programs = train_grouped(runs, progress=False)
    assert programs == 1 and traces == ["evosax:CMA_ES"] and len(runs) == 4
    # the traced values were used: different points, different paths
    thetas = {tuple(np.round(r["theta"][0, -1], 6)) for r in results}
    assert len(thetas) == 4


@pytest.mark.slow
@pytest.mark.parametrize("name", ["CMA_ES", "SNES", "Open_ES", "SimpleES", "xNES"])
def test_the_state_keeps_its_types_through_an_update(name):
    run = load_runs(quad(f"evosax:{name}"))[0]
    alg = run.method.make(run.env, run.policy, run.config)
    state = alg.init(run.theta0)
    new, metrics = jax.jit(alg.update)(state, jax.random.key(0), run.hparams)
    aval = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type), t)
    assert aval(new) == aval(state)
    assert int(metrics.rollouts) == 20


@pytest.mark.parametrize("name, words", [
    ("evosax:PSO", "population-based"),
    ("evosax:Nope", "is not an evosax strategy"),
])
def test_a_strategy_that_cannot_run_is_one_line(name, words):
    with pytest.raises(ConfigError, match=words):
        load_runs(quad(name))


def test_strategy_parameters_are_checked_by_name():
    with pytest.raises(ConfigError, match="did you mean 'c_std'"):
        load_runs(quad("evosax:CMA_ES", c_sdt=0.3))
    with pytest.raises(ConfigError, match="algo.c_std must be finite"):
        load_runs(quad("evosax:CMA_ES", c_std=float("nan")))
    run = load_runs(quad("evosax:CMA_ES", c_std=0.25))[0]
    assert run.hparams.strategy["c_std"] == 0.25
    # unset: evosax's own default for this population size
    from evosax.algorithms import CMA_ES
    default = CMA_ES(population_size=20, solution=jnp.zeros(1)).default_params.c_c
    assert run.hparams.strategy["c_c"] == pytest.approx(float(default))
    assert get_method("evosax:CMA_ES") is run.method


def test_cem_and_simple_es_as_cem_differ_only_in_where_the_spread_is_measured():
    """Same population, same elites: SimpleES (uniform weights on the best k, sgd(1), c_std
    = 1) moves the mean to the elites' mean, as CEM does, but measures the spread around the
    old mean: s_simple^2 = s_cem^2 + (mu_new - mu)^2."""
    from evosax.algorithms import SimpleES

    K, k, d = 40, 8, 3
    es = SimpleES(population_size=K, solution=jnp.zeros(d))
    es.elite_ratio = k / K
    params = es.default_params.replace(std_init=1.5, c_std=1.0)
    mu = jnp.array([0.5, -1.0, 2.0])
    state = es.init(jax.random.key(0), mu, params)
    pop, state = es.ask(jax.random.key(1), state, params)
    R = -jnp.sum((pop - jnp.array([1.0, 1.0, 1.0])) ** 2, 1)
    new, _ = es.tell(jax.random.key(2), pop, -R, state, params)
    cem_mu, cem_s, _ = refit(mu, jnp.full((d,), 1.5), pop, R, jnp.ones(K, bool), k, 1.0, 0.0)
    np.testing.assert_allclose(new.mean, cem_mu, rtol=1e-5)
    np.testing.assert_allclose(new.std ** 2, cem_s ** 2 + (cem_mu - mu) ** 2, rtol=1e-4)
    assert np.all(new.std > cem_s)
