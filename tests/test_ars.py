"""ARS (mcem_jax/methods/baselines/ars.py): the step of Mania et al.'s Algorithm 1 written out in NumPy,
antithetic pairs sharing a key, learning the synthetic problem, and one-line config errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_one_line_refusal

from mcem_jax.experiments.config import load_runs
from mcem_jax.methods.baselines.ars import ars_step
from mcem_jax.training.loop import train


def numpy_ars(delta, r_plus, r_minus, b, lr):
    """Algorithm 1, V1-t, line by line: sort the directions by max(r+, r-), keep b, divide by
    the std of the 2b returns."""
    keep = sorted(range(len(r_plus)), key=lambda k: -max(r_plus[k], r_minus[k]))[:b]
    used = [r_plus[k] for k in keep] + [r_minus[k] for k in keep]
    sigma_r = np.std(used)
    return lr / (b * sigma_r) * sum((r_plus[k] - r_minus[k]) * delta[k] for k in keep)


@pytest.mark.parametrize("b", [1, 3, 6])
def test_the_step_is_algorithm_1(b):
    rng = np.random.default_rng(b)
    delta, rp, rm = rng.normal(size=(6, 4)), rng.normal(size=6), rng.normal(size=6)
    got, _ = ars_step(jnp.asarray(delta), jnp.asarray(rp), jnp.asarray(rm), b, 0.1)
    np.testing.assert_allclose(np.asarray(got), numpy_ars(delta, rp, rm, b, 0.1), rtol=1e-5)
    flat, sigma = ars_step(jnp.asarray(delta), jnp.ones(6), jnp.ones(6), b, 0.1)
    assert float(sigma) == 0 and np.all(np.asarray(flat) == 0)       # no spread: no step


def test_pairs_are_antithetic_and_share_their_key():
    run = load_runs({"env": {"name": "synthetic"},
                     "algo": {"name": "ars", "rollouts": 8, "H": 20, "sigma": 0.2}})[0]
    alg = run.method.make(run.env, run.policy, run.config)
    plan = jax.jit(alg.ask)(alg.init(jnp.zeros(2)), jax.random.key(0), run.hparams)
    eps = np.asarray(plan.eps[:, 0])
    np.testing.assert_array_equal(eps[:4], -eps[4:])
    data = np.asarray(jax.random.key_data(plan.keys))
    np.testing.assert_array_equal(data[:4], data[4:])
    assert len({d.tobytes() for d in data[:4]}) == 4


def test_ars_learns_the_synthetic_problem():
    cfg = {"env": {"name": "synthetic"},
           "algo": {"name": "ars", "rollouts": 32, "top": 8, "H": 100, "sigma": 0.3, "lr": 0.5},
           "train": {"iterations": 30, "seeds": 2, "eval_steps": 100}}
    res = train(load_runs(cfg)[0], progress=False)
    assert np.all(res["eval_return"][:, -1] > 70)          # J* = 81.12 (docs/optimum.md)
    assert int(res["rollouts"][0, -1]) == 30 * 32


@pytest.mark.parametrize("algo, message", [
    ({"rollouts": 7}, "algo.rollouts must be even"),
    ({"rollouts": 8, "top": 5}, "algo.top = 5 must be between 0 and algo.rollouts / 2 = 4"),
    ({"lr": 0.0}, "algo.lr"),
    ({"elite": 3}, "algo.elite does not apply"),
])
def test_bad_settings_are_one_line(tmp_path, capsys, algo, message):
    cfg = {"env": {"name": "synthetic"}, "algo": {"name": "ars", **algo}}
    assert_one_line_refusal(cfg, message, tmp_path, capsys)
