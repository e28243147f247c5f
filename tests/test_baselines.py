"""The comparison methods: each gradient estimator against the closed-form gradient of a
Gaussian bandit, eNAC against the Fisher-preconditioned gradient, one trace across learning
rates, CEM converging, configs that mix up the families refused."""

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flown

from mcem_jax.core.base import Results
from mcem_jax.core.policies import linear
from mcem_jax.core.statistics import returns_from_steps
from mcem_jax.envs.base import Env
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.methods import make_algorithm
from mcem_jax.methods.baselines.cem import CEMConfig, CEMHParams
from mcem_jax.methods.baselines.gradients import PGConfig, PGHParams, estimate
from mcem_jax.training.loop import train


def explore(env, policy, theta, sigma, key, env_params, m, H, per_episode):
    """``m`` exploring rollouts of ``H`` steps, as the gradient methods' update flies them:
    ``(stats, trajectory, live, rewards, good)``."""
    horizons = jnp.full((m,), H - 1, jnp.int32)
    stats, traj = flown(env, policy, theta, sigma, horizons, jax.random.split(key, m),
                        env_params, T_max=H, per_episode=per_episode,
                        trajectory=True)
    got = returns_from_steps(Results(traj.reward, traj.mask, ~stats.finite), horizons)
    return stats, traj, got.live.astype(theta.dtype), got.rewards, got.good


C = np.array([1.0, 0.5])     # the constant observation
H = 5


class BanditParams(NamedTuple):
    peak: float = 1.0        # reward exp(-(u - peak)^2 / (2 width^2))
    width: float = 0.5


def _reset(key, params):
    obs = jnp.asarray(C, jnp.float32)
    return obs, obs


def _step(obs, action, key, params):
    r = jnp.exp(-0.5 * (action[0] - params.peak) ** 2 / params.width ** 2)
    return obs, obs, r[None], jnp.zeros((), bool)


BANDIT = Env(name="bandit", reset=_reset, step=_step, params_type=BanditParams, obs_size=2,
             action_size=1)
POLICY = linear(2)
THETA = np.array([0.2, 0.4])
SIGMA = 0.3


def true_gradient(theta, sigma):
    """J(theta) = H E[r], u = (theta + eps) . c ~ N(theta . c, sigma^2 |c|^2): closed form."""
    p = BanditParams()
    v = p.width ** 2 + sigma ** 2 * C @ C
    mu = theta @ C
    J = H * p.width / np.sqrt(v) * np.exp(-0.5 * (mu - p.peak) ** 2 / v)
    return J * (-(mu - p.peak) / v) * C


def batches(method, per_episode=False, m=4000, n=10):
    """``n`` independent estimates from ``m`` rollouts each, and the batches' raw data."""
    sigma = jnp.full((2,), SIGMA, jnp.float32)

    @jax.jit
    def one(key):
        _, traj, live, rewards, good = explore(BANDIT, POLICY, jnp.asarray(THETA, jnp.float32),
                                               sigma, key, BanditParams(), m, H, per_episode)
        return estimate(method, traj.eps, live, rewards, good, sigma, per_episode)[0]

    return np.stack([np.asarray(one(jax.random.key(i))) for i in range(n)])


@pytest.mark.parametrize("method,per_episode", [("reinforce", False), ("gpomdp", False),
                                                ("reinforce", True), ("gpomdp", True)])
def test_likelihood_ratio_gradients_are_unbiased(method, per_episode):
    g = batches(method, per_episode)
    truth = true_gradient(THETA, SIGMA)
    mean, se = g.mean(0), g.std(0, ddof=1) / np.sqrt(len(g))
    # within 4 standard errors, and the test is sharp: the error bar is < 10% of the gradient
    assert np.all(np.abs(mean - truth) < 4 * se + 1e-3), (mean, truth, se)
    assert np.all(se < 0.1 * np.abs(truth)), (se, truth)


def test_gpomdp_has_less_variance_than_reinforce():
    # per-step exploration: later exploration cannot explain earlier rewards
    assert np.all(batches("gpomdp").var(0) < batches("reinforce").var(0))


def test_enac_is_the_fisher_preconditioned_gradient():
    sigma = jnp.full((2,), SIGMA, jnp.float32)
    _, traj, live, rewards, good = jax.jit(
        lambda k: explore(BANDIT, POLICY, jnp.asarray(THETA, jnp.float32), sigma, k,
                          BanditParams(), 20000, H, False))(jax.random.key(5))
    w = np.asarray(estimate("enac", traj.eps, live, rewards, good, sigma, False)[0])
    # on the sample: the regression's slope is Cov(psi)^-1 Cov(psi, R) exactly
    psi = np.asarray(jnp.sum(traj.eps, 1) / SIGMA ** 2, np.float64)
    R = np.asarray(rewards.sum(1), np.float64)
    F = np.cov(psi.T)
    g = np.cov(psi.T, R)[:2, 2]
    np.testing.assert_allclose(w, np.linalg.solve(F, g), rtol=2e-3)
    # in expectation: F = (H / sigma^2) I for per-step exploration, so w = sigma^2/H grad J
    np.testing.assert_allclose(F, H / SIGMA ** 2 * np.eye(2), rtol=0.05, atol=1.0)
    np.testing.assert_allclose(w, SIGMA ** 2 / H * true_gradient(THETA, SIGMA), rtol=0.1)


def test_finite_differences_match_the_deterministic_gradient():
    alg = make_algorithm(BANDIT, POLICY, PGConfig(algo="fd", rollouts=20, T_max=H))
    hp = PGHParams(lr=1.0, sigma=jnp.full((2,), 0.01), env=BanditParams())
    state, metrics = jax.jit(alg.update)(alg.init(jnp.asarray(THETA)), jax.random.key(0), hp)
    step = np.asarray(state.theta) - THETA            # sgd, lr 1: the step is the gradient
    mu = THETA @ C
    truth = H * np.exp(-0.5 * (mu - 1.0) ** 2 / 0.25) * (-(mu - 1.0) / 0.25) * C
    np.testing.assert_allclose(step, truth, rtol=0.02)
    assert int(metrics["rollouts"]) == 21


def test_cem_converges_on_the_bandit():
    alg = make_algorithm(BANDIT, POLICY, CEMConfig(rollouts=40, T_max=H, elite=8))
    hp = CEMHParams(sigma=jnp.ones(2), env=BanditParams(), alpha=0.8, noise=0.01)
    state = alg.init(jnp.zeros(2))
    update = jax.jit(alg.update)
    for i in range(20):
        state, _ = update(state, jax.random.key(i), hp)
    assert abs(float(np.asarray(state.theta) @ C) - 1.0) < 0.05


@pytest.mark.parametrize("config", [PGConfig(algo="reinforce", rollouts=8, T_max=H),
                                    PGConfig(algo="gpomdp", rollouts=8, T_max=H, optimizer="adam"),
                                    PGConfig(algo="enac", rollouts=8, T_max=H),
                                    PGConfig(algo="fd", rollouts=8, T_max=H)])
def test_one_trace_across_learning_rates(config):
    chex.clear_trace_counter()        # the methods share make_pg's update: count each anew
    alg = make_algorithm(BANDIT, POLICY, config)
    counted = chex.assert_max_traces(alg.update, n=1)
    sweep = jax.jit(jax.vmap(counted, in_axes=(None, None, 0)))
    state = alg.init(jnp.asarray(THETA))
    hp = lambda lrs: PGHParams(lr=jnp.asarray(lrs), sigma=jnp.full((3, 2), SIGMA),
                               env=BanditParams(jnp.ones(3), jnp.full(3, 0.5)),
                               lr_decay=jnp.ones(3), max_norm=jnp.full(3, jnp.inf))
    a, _ = sweep(state, jax.random.key(0), hp([0.01, 0.1, 1.0]))
    b, _ = sweep(state, jax.random.key(0), hp([0.02, 0.2, 2.0]))   # new values: no new trace
    steps = np.linalg.norm(np.asarray(a.theta) - THETA, axis=1)
    assert steps[0] < steps[1] < steps[2]        # the learning rate is really used
    assert not np.allclose(np.asarray(a.theta), np.asarray(b.theta))


@pytest.mark.slow
def test_configs_choose_the_method_and_refuse_keys_of_another_family():
    base = {"env": {"name": "synthetic"}, "algo": {"rollouts": 10, "H": 20},
            "train": {"iterations": 3, "seeds": 2, "eval_steps": 20}}
    for name in ("reinforce", "gpomdp", "enac", "fd", "cem"):
        run = load_runs(base, [f'algo.name="{name}"'])[0]
        res = train(run, progress=False)
        assert res["theta"].shape == (2, 4, 2) and np.all(np.isfinite(res["theta"]))
        assert res["rollouts"][0, -1] == 3 * (11 if name == "fd" else 10)
    for sets, msg in [(['algo.name="mcem"', "algo.lr=0.1"], "algo.lr does not apply.*mcem"),
                      (['algo.name="reinforce"', "algo.gamma=0.9"], "algo.gamma does not apply"),
                      (['algo.name="cem"', 'algo.optimizer="adam"'], "algo.optimizer does not"),
                      (['algo.name="reinforce"', 'algo.optimizer="rmsprop"'], "optimizer must be"),
                      (['algo.name="enac"', "algo.lr=-1.0"], "algo.lr must be > 0"),
                      (['algo.name="reinforce"', "algo.rollouts=1"], "rollouts must be >= 2")]:
        with pytest.raises(ConfigError, match=msg):
            load_runs(base, sets)


def test_candidates_sharing_one_key_fly_the_numbers_of_that_key_broadcast():
    """``rollout.candidates`` with one key (finite differences' common random numbers) draws
    the batch's noise once: the candidates' returns are those of the key given to each (to
    float rounding: XLA fuses the two programs differently), and each candidate sees the
    same noise (two equal candidates earn the same)."""
    from mcem_jax.core.rollout import candidates
    from mcem_jax.experiments.registry import get_env

    env = get_env("synthetic")
    pol = env.policy(env)
    params = jnp.asarray([[0.5, -0.2], [0.5, -0.2], [1.0, 0.3], [-0.4, 0.8]], jnp.float32)
    hp = env.params_type(noise=0.05, width=1.0)         # a reward everywhere
    key = jax.random.key(3)
    shared = candidates(env, pol, params, key, hp, T=60)
    each = candidates(env, pol, params, jnp.broadcast_to(key, (4,)), hp, T=60)
    np.testing.assert_allclose(np.asarray(shared.ret), np.asarray(each.ret), rtol=1e-5)
    assert float(shared.ret[0, 0]) == float(shared.ret[1, 0])
    other = candidates(env, pol, params, jax.random.split(key, 4), hp, T=60)
    assert not np.allclose(np.asarray(other.ret[0]), np.asarray(other.ret[1]))
