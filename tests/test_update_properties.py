"""Invariances of the update, masking of variable horizons, horizon sampling, traces."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import COUNT_ENV, CountParams, em_stats

from mcem_jax.core.horizons import horizon_probabilities, sample_horizons
from mcem_jax.core.policies import linear
from mcem_jax.core.rollout import rollout
from mcem_jax.envs import scale_rewards
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.em import EMConfig, EMHParams, make_em

ENV = get_env("synthetic")
POLICY = get_policy(ENV)
THETA = jnp.array([-3.0, 2.0])


def hparams(sigma=1.0, gamma=0.95, delta=0.99, noise=0.01):
    # sigma = 0 (no exploration) is a limit case EMHParams refuses when built: set it past the
    # check with _replace, as a traced value would be
    hp = EMHParams(gamma, delta, jnp.ones((2,)), ENV.make_params(noise=noise))
    return hp._replace(sigma=jnp.full((2,), sigma))


def one_update(env=ENV, sigma=1.0, key=0, **cfg):
    alg = make_em(env, POLICY, EMConfig(**{"rollouts": 40, "T_max": 60, **cfg}))
    state, metrics = jax.jit(alg.update)(alg.init(THETA), jax.random.key(key), hparams(sigma))
    return np.asarray(state.theta), metrics


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mcem", "power"])
def test_scaling_rewards_leaves_update_unchanged(algo):
    base, _ = one_update(algo=algo)
    for c in (0.01, 7.0):
        scaled, _ = one_update(env=scale_rewards(ENV, c), algo=algo)
        np.testing.assert_allclose(scaled, base, rtol=2e-5, atol=1e-6)
    assert not np.allclose(base, THETA)


@pytest.mark.parametrize("algo", ["mcem", "power"])
def test_zero_exploration_leaves_theta_unchanged(algo):
    theta, metrics = one_update(algo=algo, sigma=0.0)
    np.testing.assert_array_equal(theta, np.asarray(THETA))
    assert float(metrics["explore_return"]) > 0      # there was reward, the step was zero


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["mcem", "power"])
def test_best_m_of_m_equals_no_selection(algo):
    plain, _ = one_update(algo=algo, elite=0)
    all_of_them, _ = one_update(algo=algo, elite=40)
    np.testing.assert_array_equal(plain, all_of_them)
    fewer, _ = one_update(algo=algo, elite=4)
    assert not np.allclose(fewer, plain)


def test_rollout_contributes_nothing_after_its_horizon():
    policy = linear(2)
    sigma = jnp.ones(2)
    key = jax.random.key(1)
    b0, rho = 0.05, 0.95

    def stats(T_max, horizon, params):
        s, _ = rollout(COUNT_ENV, policy, jnp.zeros(2), sigma, horizon, key, params,
                       em_stats(COUNT_ENV, policy, b0, rho), T_max=T_max)
        return s

    short = stats(6, 5, CountParams())                      # exactly 6 steps: t = 0..5
    # a longer scan whose steps after the horizon would add huge or NaN rewards
    for bad in (1e6, float("nan")):
        long = stats(40, 5, CountParams(bad_after=6, bad_value=bad))
        for a, b in zip(jax.tree.leaves(short), jax.tree.leaves(long), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
        assert bool(long.finite)
    assert int(short.steps) == 6
    # and a NaN inside the horizon is caught
    caught = stats(40, 10, CountParams(bad_after=6, bad_value=float("nan")))
    assert not bool(caught.finite)


@pytest.mark.parametrize("truncation", ["renormalise", "clip"])
@pytest.mark.parametrize("delta", [0.9, 0.99, 1.0])
def test_horizons_follow_truncated_geometric_prior(truncation, delta):
    T_max, n = 50, 200_000
    T = np.asarray(sample_horizons(jax.random.key(0), n, delta, T_max, truncation))
    assert T.min() >= 0 and T.max() < T_max
    freq = np.bincount(T, minlength=T_max) / n
    p = np.asarray(horizon_probabilities(delta, T_max, truncation))
    np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-5)
    # binomial standard error is at most sqrt(0.25 / n) ~ 1.1e-3; allow 5 of them
    np.testing.assert_allclose(freq, p, atol=5.5e-3)


@pytest.mark.slow
def test_one_trace_for_many_traced_hyperparameters():
    alg = make_em(ENV, POLICY, EMConfig(rollouts=16, T_max=20, elite=3))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def update(state, key, hp):
        return alg.update(state, key, hp)

    state = alg.init(THETA)
    thetas = []
    for i, (g, d, s, noise) in enumerate([(0.95, 0.99, 1.0, 0.003), (0.85, 0.99, 0.5, 0.01),
                                          (0.5, 0.9, 2.0, 0.03), (0.9, 1.0, 0.1, 0.0)]):
        hp = EMHParams(jnp.float32(g), jnp.float32(d), jnp.full((2,), s, jnp.float32),
                       jax.tree.map(jnp.float32, ENV.make_params(noise=noise))
                       ._replace(sparse=jnp.bool_(i % 2)))
        new, _ = update(state, jax.random.key(i), hp)
        thetas.append(np.asarray(new.theta))
    assert len({t.tobytes() for t in thetas}) == 4
    # a sweep over the same values is a vmap of the same function
    hps = EMHParams(jnp.array([0.9, 0.8]), jnp.array([0.99, 0.95]), jnp.ones((2, 2)),
                    jax.tree.map(lambda v: jnp.full((2,), v), ENV.make_params(noise=0.01)))
    new, _ = jax.jit(jax.vmap(alg.update, in_axes=(None, None, 0)))(state, jax.random.key(0), hps)
    assert new.theta.shape == (2, 2)
