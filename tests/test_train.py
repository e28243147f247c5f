"""Training: reproducible seeds, learning, and clear handling of bad environment data."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.algorithms.em import EMConfig, EMHParams, make_em
from mcem_jax.config import load_runs
from mcem_jax.train import TrainingError, train

from helpers import COUNT_ENV, CountParams
from mcem_jax.policies import linear


def small(**algo):
    return {"env": {"name": "synthetic", "noise": 0.003},
            "algo": {"rollouts": 30, "T_max": 60, **algo},
            "train": {"iterations": 12, "seeds": 3, "eval_rollouts": 5, "eval_steps": 60}}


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


@pytest.mark.parametrize("algo", ["mcem", "power"])
def test_learning_improves_the_deterministic_policy(algo):
    res = train(load_runs(small(name=algo, H=60))[0], progress=False)
    y = res["eval_return"]
    assert y[:, 0].max() < 1.0           # from theta = 0 the policy earns nothing
    assert y[:, -1].min() > 20.0         # every seed learned
    assert res["rollouts"][0, -1] == 12 * 30
    assert np.all(np.diff(res["env_steps"], axis=1) > 0)


def make_count_run(params, on_nonfinite="error"):
    run = load_runs(small())[0]
    return dataclasses.replace(run, env=COUNT_ENV, policy=linear(2), on_nonfinite=on_nonfinite,
                               hparams=run.hparams._replace(env=params), iterations=3)


def test_negative_rewards_are_a_clear_error():
    with pytest.raises(TrainingError, match="negative reward.*needs them >= 0"):
        train(make_count_run(CountParams(offset=-5.0)), progress=False)


def test_negative_rewards_leave_theta_unchanged_in_the_bare_update():
    alg = make_em(COUNT_ENV, linear(2), EMConfig(rollouts=8, T_max=10))
    state, metrics = alg.update(alg.init(jnp.ones(2)), jax.random.key(0),
                                EMHParams(0.9, 0.99, jnp.ones(2), CountParams(offset=-5.0)))
    assert bool(metrics["negative_reward"])
    np.testing.assert_array_equal(np.asarray(state.theta), np.ones(2))


def test_nan_from_the_environment_is_an_error_or_dropped():
    nan_env = CountParams(bad_after=3, bad_value=float("nan"))
    with pytest.raises(TrainingError, match="NaN or inf"):
        train(make_count_run(nan_env), progress=False)
    res = train(make_count_run(nan_env, on_nonfinite="drop"), progress=False)
    assert np.all(np.isfinite(res["theta"]))
