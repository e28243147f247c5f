"""The KL-bounded weighting (mcem_jax.core.temperature, mcem_jax.methods.accel.weighting), REPS
and the adapted covariance, each against a NumPy transcription of its paper's equations on a
fixed batch; scale-freedom of the trained methods; bad input.

MushroomRL's and Pyrado's REPS cannot be installed into the test environment (MushroomRL 1.10
pulls in torch and pygame, Pyrado is not on PyPI), so the reference is REPS's dual (Deisenroth,
Neumann & Peters 2013, eq 2.66) minimised by scipy, as MushroomRL's ``REPS._update`` does.
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from mcem_jax import Results, train_batch
from mcem_jax.core import temperature
from mcem_jax.core.horizons import geometric_weights
from mcem_jax.core.statistics import stats_from_steps
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.accel import weighting
from mcem_jax.methods.em import EMConfig, EMHParams, PoWERHParams, REPSConfig, make_em
from mcem_jax.training.run import make_run
from mcem_jax.training.loop import train


_solve = jax.jit(temperature.solve)      # compiled once (eagerly, each loop compiles alone)


def dual_eta(s, eps):
    """REPS's temperature: argmin g(eta) = eta eps + eta log mean exp((s - max s) / eta) + max s,
    minimised in log eta (scipy, bounded)."""
    s = np.asarray(s, np.float64)
    top = s.max()

    def g(log_eta):
        eta = np.exp(log_eta)
        return eta * eps + eta * np.log(np.mean(np.exp((s - top) / eta))) + top
    spread = np.log(s.max() - s.min())
    res = minimize_scalar(g, bounds=(spread - 20, spread + 20), method="bounded",
                          options={"xatol": 1e-10})
    return float(np.exp(res.x))


def reps_weights(s, eta):
    z = np.exp((np.asarray(s, np.float64) - np.max(s)) / eta)
    return z / z.sum()


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_the_temperature_minimises_reps_dual(scale):
    s = scale * np.random.default_rng(0).normal(size=40)
    for eps in (0.1, 0.5, 1.0, 2.0):
        p, eta, kl = _solve(jnp.asarray(s, jnp.float32), jnp.ones(40), eps)
        want = dual_eta(s, eps)
        np.testing.assert_allclose(float(eta), want, rtol=2e-3)
        np.testing.assert_allclose(np.asarray(p), reps_weights(s, want), rtol=5e-3, atol=1e-6)
        q = np.full(40, 1 / 40)
        got_kl = np.sum(np.asarray(p) * np.log(np.maximum(np.asarray(p), 1e-30) / q))
        np.testing.assert_allclose(got_kl, eps, rtol=2e-3)
        np.testing.assert_allclose(float(kl), eps, rtol=2e-3)


def test_the_weights_do_not_see_the_scores_scale_or_offset():
    s = jnp.asarray(np.random.default_rng(1).normal(size=30), jnp.float32)
    q = jnp.asarray(np.random.default_rng(2).uniform(0.5, 2.0, 30), jnp.float32)
    p = _solve(s, q, 0.8)[0]
    for a, c in ((1e-3, 0.0), (1e3, 0.0), (1.0, 1e3), (7.0, -50.0)):
        np.testing.assert_allclose(np.asarray(_solve(a * s + c, q, 0.8)[0]),
                                   np.asarray(p), rtol=2e-3, atol=1e-6)


def test_the_temperature_at_its_limits():
    q = jnp.array([1.0, 1.0, 0.0, 1.0])
    s = jnp.array([3.0, 3.0, 100.0, 3.0])        # the excluded sample's score is not seen
    p, eta, kl = _solve(s, q, 0.5)
    np.testing.assert_allclose(np.asarray(p), [1 / 3, 1 / 3, 0, 1 / 3], rtol=1e-6)
    assert np.isinf(float(eta)) and float(kl) == 0.0
    # a bound past log(n) lets all the weight go to the best sample
    p = _solve(jnp.array([0.0, 1.0, 2.0]), jnp.ones(3), 5.0)[0]
    np.testing.assert_allclose(np.asarray(p), [0, 0, 1], atol=1e-6)
    # a NaN score is excluded, not spread
    p = _solve(jnp.array([0.0, jnp.nan, 2.0]), jnp.ones(3), 0.3)[0]
    assert float(p[1]) == 0.0 and np.isclose(float(jnp.sum(p)), 1.0)


def test_the_mixture_of_two_temperatures_meets_the_bound():
    kls = jnp.array([3.0, 2.0, 1.2, 0.4, 0.1, 0.0])
    w, within = temperature.mix(kls, 0.8)
    np.testing.assert_allclose(np.asarray(w), [0, 0, 0.5, 0.5, 0, 0], atol=1e-6)
    assert bool(within) and np.isclose(float(jnp.sum(w * kls)), 0.8)
    w, within = temperature.mix(kls, 10.0)           # the coolest is within: all on it
    np.testing.assert_allclose(np.asarray(w), [1, 0, 0, 0, 0, 0])
    w, within = temperature.mix(jnp.array([3.0, 2.0]), 0.5)    # none within: the warmest
    assert not bool(within) and np.asarray(w).tolist() == [0.0, 1.0]


# ---------------------------------------------------------------------------------------------
# The two forms on a fixed batch, against NumPy

def batch(seed, m=6, T=9, d=2, per_episode=False):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(m, T)) * 3.0 - 1.0           # costs and rewards of any sign
    eps = rng.normal(size=(m, 1 if per_episode else T, d))
    horizons = rng.integers(2, T, size=m)
    return rewards, eps, horizons


# the functions under test, compiled once each (run eagerly, each of their loops and ops
# compiles alone: three times the time)
_stats = jax.jit(stats_from_steps, static_argnums=(5, 6), static_argnames="weighting")
_step = jax.jit(weighting.step, static_argnums=2)


def numpy_step_form(rewards, eps, horizons, b, w, bound, anchor):
    """The step form by its definition: p_it ~ w_i b(t) (t+1) exp(r_it / eta_g) over the counted
    steps, KL(p_g || q) per grid temperature, the mixture at the bound, and the update
    sum_it p_it E_it / (t + 1)."""
    m, T = rewards.shape
    eps = np.broadcast_to(eps, (m, T, eps.shape[-1]))
    t = np.arange(T)
    counted = t[None] <= horizons[:, None]
    q = np.where(counted, w[:, None] * b[None] * (t + 1)[None], 0.0)
    q = q / q.sum()
    E = np.cumsum(eps, 1)
    etas = anchor * np.asarray(temperature.grid(), np.float64)
    r = np.where(counted, rewards, -np.inf)
    ps, kls = [], []
    for eta in etas:
        z = np.where(counted, np.exp((r - r.max()) / eta), 0.0) * q
        p = z / z.sum()
        ps.append(p)
        kls.append(np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1) / np.where(q > 0, q, 1)),
                                   0.0)))
    kls = np.array(kls)
    j = int(np.argmax(kls <= bound))
    lam = 0.0 if j == 0 else (bound - kls[j]) / (kls[j - 1] - kls[j])
    p = (1 - lam) * ps[j] + (lam * ps[j - 1] if j else 0.0)
    return np.einsum("it,itd->d", p, E / (t + 1)[None, :, None])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_step_form_is_its_definition(seed):
    rewards, eps, horizons = batch(seed)
    gamma, delta = 0.9, 0.97
    b0, rho = geometric_weights(gamma, delta)
    b = b0 * rho ** np.arange(rewards.shape[1])
    anchor = jnp.array([2.5], jnp.float32)
    stats = _stats(jnp.asarray(eps, jnp.float32), jnp.asarray(horizons),
                   Results(jnp.asarray(rewards, jnp.float32)), jnp.float32(b0),
                   jnp.float32(rho), (0, 0), 1, weighting="step", anchor=anchor)
    w = 1.0 / (horizons + 1.0)
    bound = 0.6
    num, den, _, extra = _step(stats, jnp.asarray(w, jnp.float32)[:, None], (0, 0),
                               jnp.float32(bound), anchor)
    got = np.sum(w[:, None] * np.asarray(num), 0) / np.sum(w * np.asarray(den)[:, 0])
    np.testing.assert_allclose(got, numpy_step_form(rewards, eps, horizons, b, w, bound, 2.5),
                               rtol=2e-4, atol=1e-5)
    np.testing.assert_allclose(float(extra["kl"][0]), bound, rtol=1e-4)
    # the anchor is the spread of the rewards, q-weighted (q_it = w_i b(t) (t + 1))
    t = np.arange(rewards.shape[1])
    q = np.where(t[None] <= horizons[:, None], w[:, None] * b[None] * (t + 1)[None], 0.0)
    np.testing.assert_allclose(float(weighting.spread(stats, jnp.asarray(w, jnp.float32)[:, None])[0]),
                               np.sqrt(np.cov(rewards.ravel(), aweights=q.ravel(), ddof=0)),
                               rtol=1e-4)
    # a shift of every reward changes nothing (the running maximum takes it out)
    shifted = _stats(jnp.asarray(eps, jnp.float32), jnp.asarray(horizons),
                     Results(jnp.asarray(rewards + 500.0, jnp.float32)),
                     jnp.float32(b0), jnp.float32(rho), (0, 0), 1, weighting="step",
                     anchor=anchor)
    num2, den2, _, _ = _step(shifted, jnp.asarray(w, jnp.float32)[:, None], (0, 0),
                             jnp.float32(bound), anchor)
    np.testing.assert_allclose(np.sum(w[:, None] * np.asarray(num2), 0)
                               / np.sum(w * np.asarray(den2)[:, 0]), got, rtol=2e-3, atol=1e-4)


SYN = get_env("synthetic")
SYN_POLICY = get_policy(SYN)


def test_the_episode_form_is_reps_on_a_fixed_batch():
    """PoWER with one draw per rollout and the episode form: theta + sum_i p_i eps_i with REPS's
    p (eq 2.66's dual minimised by scipy), and REPS's config the same update."""
    m, T, bound = 12, 20, 0.9
    rewards = np.random.default_rng(3).normal(size=(m, T)) * 4.0 - 2.0
    for cfg in (EMConfig(algo="power", rollouts=m, T_max=T, exploration="episode",
                         weighting="episode"), REPSConfig(rollouts=m, H=T, covariance="none")):
        alg = make_em(SYN, SYN_POLICY, cfg)
        hp = PoWERHParams(sigma=jnp.array([1.0, 0.5]), env=SYN.make_params(), kl_bound=bound)
        state = alg.init(jnp.array([-1.0, 2.0]))
        plan = jax.jit(alg.ask)(state, jax.random.key(0), hp)
        new, metrics = jax.jit(alg.tell)(state, plan, Results(jnp.asarray(rewards, jnp.float32)),
                                         hp)
        R = rewards.sum(1)
        eta = dual_eta(R, bound)
        want = np.asarray(state.theta) + reps_weights(R, eta) @ np.asarray(plan.eps)[:, 0]
        np.testing.assert_allclose(np.asarray(new.theta), want, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(float(metrics.extra["kl_temperature"]), eta, rtol=2e-3)
        assert not bool(metrics.negative_reward)


def test_the_full_covariance_is_pi2_cma_on_a_fixed_batch():
    """C_{k+1} = sum_i p_i eps_i eps_i^T about the old mean (Stulp & Sigaud 2012, eq 6), and the
    next exploration is drawn from it."""
    m, T, bound = 16, 10, 1.0
    rewards = np.random.default_rng(4).normal(size=(m, T))
    alg = make_em(SYN, SYN_POLICY, REPSConfig(rollouts=m, H=T, covariance="full"))
    sigma = np.array([1.0, 0.5])
    hp = PoWERHParams(sigma=jnp.asarray(sigma), env=SYN.make_params(), kl_bound=bound,
                      sigma_band=jnp.array([0.01, 100.0]))
    state = alg.init(jnp.zeros(2))
    plan = jax.jit(alg.ask)(state, jax.random.key(1), hp)
    new, _ = jax.jit(alg.tell)(state, plan, Results(jnp.asarray(rewards, jnp.float32)), hp)
    R = rewards.sum(1)
    p = reps_weights(R, dual_eta(R, bound))
    e = np.asarray(plan.eps)[:, 0]
    c = np.einsum("n,ni,nj->ij", p, e, e)
    L = np.asarray(new.chol)
    np.testing.assert_allclose(np.outer(sigma, sigma) * (L @ L.T), c, rtol=2e-3, atol=1e-5)
    later = jax.jit(alg.ask)(new, jax.random.key(2), hp).eps[:, 0]
    z = np.linalg.solve(sigma[:, None] * L, np.asarray(later).T)    # whitened: unit normals
    assert abs(np.mean(z)) < 0.6 and 0.4 < np.std(z) < 1.6


# ---------------------------------------------------------------------------------------------
# Scale-freedom of whole trainings

LQR = get_env("lqr")


class Scaled(NamedTuple):
    """The parameters of :func:`traced_scale`'s environment: the inner ones and the reward's
    factor and shift, traced (so every scale trains in one compiled program)."""
    inner: object
    factor: object = 1.0
    shift: object = 0.0


def traced_scale(env):
    """``env`` with each reward ``r`` replaced by ``factor * r + shift``, the numbers read
    from its parameters (:class:`Scaled`): ``scale_rewards`` with the scale traced."""
    def step(state, action, key, params):
        state, obs, reward, done = env.step(state, action, key, params.inner)
        return state, obs, reward * params.factor + params.shift, done
    return dataclasses.replace(env, name=f"{env.name}*traced", params_type=Scaled,
                               reset=lambda key, params: env.reset(key, params.inner),
                               step=step, step_noise=None, noise=None,
                               check_params=lambda params: None)


def finals(env, cfg, hp, scales):
    """The mean over the seeds (2 on the LQR, 16 on the synthetic problem, where MCEM's seeds
    part chaotically from float rounding after a few iterations: see the next test) of the
    final deterministic return, rescaled back, for each ``(factor, shift)`` of ``scales``, all
    trained as one program (:func:`mcem_jax.train_batch`); and the first scale's start (the
    return of ``theta_0``)."""
    env2 = traced_scale(env)
    steps = getattr(cfg, "H", None) or cfg.T_max
    lqr = env is LQR
    policy = get_policy(env2, "linear" if lqr else "default")
    runs = [make_run(env2, policy, cfg,
                     hp._replace(env=Scaled(env.make_params(), jnp.float32(f), jnp.float32(s))),
                     iterations=25 if lqr else 40, seeds=2 if lqr else 16, eval_steps=steps)
            for f, s in scales]
    got = train_batch(runs, progress=False)
    y = [(np.asarray(r["eval_return"]) - s * steps) / f for r, (f, s) in zip(got, scales)]
    return [float(np.mean(v[:, -1])) for v in y], float(np.mean(y[0][:, 0]))


def configs(problem):
    """PoWER, MCEM and REPS at their documented kl_bound (1, 2, 1): on the LQR 20 rollouts of 50 steps, on the synthetic
    problem its default run's 50 rollouts of 100 steps (configs/synthetic.toml)."""
    m, T, sigma = (20, 50, 0.5) if problem == "lqr" else (50, 100, 1.0)
    s = jnp.full(2, sigma)
    return {
        "power": (EMConfig(algo="power", rollouts=m, T_max=T, weighting="episode"),
                  PoWERHParams(sigma=s, env=None, kl_bound=1.0)),
        "mcem": (EMConfig(algo="mcem", rollouts=m, T_max=T, weighting="step"),
                 EMHParams(gamma=0.95, delta=0.99, sigma=s, env=None, kl_bound=2.0)),
        "reps": (REPSConfig(rollouts=m, H=T), PoWERHParams(sigma=s, env=None, kl_bound=1.0)),
    }


@pytest.mark.parametrize("method,problem", [
    pytest.param(m, p, marks=[] if (m, p) == ("power", "lqr") else [pytest.mark.slow])
    for p in ("lqr", "synthetic") for m in configs("lqr") if (m, p) != ("mcem", "synthetic")])
def test_rewards_scaled_or_shifted_train_the_same(method, problem):
    """Multiplying the rewards by 1e-3 or 1e3, or adding a constant, moves the final return
    (rescaled back) by under 2%, on the LQR's cost and on the synthetic problem. The constant
    is 100 on the LQR (costs of about 1 a step) and 1 on the synthetic problem, whose rewards
    start near 1e-6: float32 keeps 24 bits, so adding c rounds away differences below c / 2^24
    before any method sees them (docs/guide.md, "Rewards of any scale").

    Not asserted: MCEM on the synthetic problem, whose 16 seeds' mean moved by up to 4.5%
    (2026-12-22: 3.2% at x1e3 with kl_bound 2, 4.5% at +1 with kl_bound 1). Its iterates are
    the unscaled ones' to float rounding for 6 updates (the next test); then its per-step
    exploration and random horizons amplify that rounding (its seeds part after about 8
    iterations), and a shift makes float32 erase the rewards below 6e-8.
    docs/lqr_results.md reports the numbers each time it is rerun."""
    cfg, hp = configs(problem)[method]
    env = LQR if problem == "lqr" else SYN
    scales = [(1.0, 0.0), (1e-3, 0.0), (1e3, 0.0), (1.0, 100.0 if problem == "lqr" else 1.0)]
    (base, *others), start = finals(env, cfg, hp, scales)
    for (factor, shift), got in zip(scales[1:], others):
        assert abs(got - base) <= 0.02 * abs(base), (factor, shift, got, base)
    assert base > start + 0.1 * abs(start)           # and it learned


@functools.cache
def _step_form():
    """MCEM's step form on the synthetic problem with the reward's scale traced
    (:func:`traced_scale`): one compiled update for every scale."""
    env = traced_scale(SYN)
    cfg, hp = configs("synthetic")["mcem"]
    alg = make_em(env, get_policy(env), cfg)
    return alg, jax.jit(alg.update), hp


@functools.cache
def step_form_iterates(factor: float, shift: float):
    """``(theta, temperature, anchor)`` after each of six updates of MCEM's step form on the
    synthetic problem whose rewards are ``factor * r + shift``."""
    alg, update, hp = _step_form()
    h = hp._replace(env=Scaled(SYN.make_params(), jnp.float32(factor), jnp.float32(shift)))
    state, got = alg.init(jnp.zeros(2)), []
    for i in range(6):
        state, m = update(state, jax.random.fold_in(jax.random.key(0), i), h)
        got.append((np.asarray(state.theta), float(m.extra["kl_temperature"]),
                    float(state.anchor[0])))
    return got


@pytest.mark.parametrize("factor,shift", [(1e-3, 0.0), (1e3, 0.0), (1.0, 1.0)])
def test_the_step_forms_iterates_do_not_see_the_rewards_scale(factor, shift):
    """MCEM's step form: six updates on the synthetic problem with the rewards scaled or
    shifted give the same theta, temperature (rescaled) and anchor to float rounding (a shift
    by 1 costs float32 the rewards' last bits: 6e-8 of each, so a looser tolerance)."""
    tol = 1e-4 if shift == 0 else 2e-3
    for (a, eta, anchor), (b, eta2, anchor2) in zip(step_form_iterates(1.0, 0.0),
                                                    step_form_iterates(factor, shift)):
        np.testing.assert_allclose(b, a, rtol=tol, atol=tol / 10)
        np.testing.assert_allclose(eta2 / factor, eta, rtol=10 * tol)
        np.testing.assert_allclose(anchor2 / factor, anchor, rtol=10 * tol)


# ---------------------------------------------------------------------------------------------
# Bad input

@pytest.mark.parametrize("key,value,match", [
    ("algo.kl_bound", "-1", "algo.kl_bound must be >= 0"),
    ("algo.kl_bound", "nan", "algo.kl_bound"),
    ("algo.kl_bound", "'much'", "algo.kl_bound"),
    ("algo.covariance", "'round'", "algo.covariance must be one of"),
    ("algo.kl_form", "'rollout'", "algo.kl_form must be one of"),
])
def test_bad_weighting_keys_are_one_line(tmp_path, key, value, match):
    from mcem_jax.experiments.config import ConfigError, load_runs
    cfg = tmp_path / "c.toml"
    cfg.write_text('[env]\nname = "lqr"\n[algo]\nname = "power"\n' + f"{key.split('.')[1]} = "
                   f"{value}\n")
    with pytest.raises(ConfigError, match=match) as err:
        load_runs(cfg)
    assert "\n" not in str(err.value)


def test_covariance_combinations_that_cannot_work_are_refused():
    with pytest.raises(ValueError, match="algo.covariance = 'full' needs algo.exploration"):
        make_em(SYN, SYN_POLICY, EMConfig(algo="power", covariance="full"))
    with pytest.raises(ValueError, match="leave algo.variance"):
        make_em(SYN, SYN_POLICY, EMConfig(algo="power", covariance="diag", variance="adapt"))
    heli = get_env("helicopter_channels")
    with pytest.raises(ValueError, match="needs one reward channel"):
        make_em(heli, get_policy(heli), REPSConfig(covariance="full"))
    with pytest.raises(ValueError, match="algo.kl_bound must be > 0"):
        PoWERHParams(sigma=1.0, env=None, kl_bound=-0.5)


# ---------------------------------------------------------------------------------------------
# MORE (Abdolmaleki et al. 2015) against its equations in parameter space

def numpy_more(theta, R_ret, b, Q, eps, kappa, h0, diag=False):
    """The paper's step in parameter space: the quadratic surrogate by least squares on the
    standardised returns (A negative definite, the linear part refitted; ``diag``: A diagonal),
    then the dual of eq 7 minimised over (eta, omega) >= 0 by scipy, and eqs 4-6."""
    from scipy.optimize import minimize
    n, d = theta.shape
    y = (R_ret - R_ret.mean()) / R_ret.std()
    i, j = np.triu_indices(d)
    if diag:
        beta = np.linalg.lstsq(np.concatenate([np.ones((n, 1)), theta, theta ** 2], 1), y,
                               rcond=None)[0]
        assert np.all(beta[1 + d:] < -1e-3)        # no clipping: it would not be the same here
        A = np.diag(beta[1 + d:])
    else:
        phi = np.concatenate([np.ones((n, 1)), theta, theta[:, i] * theta[:, j]], 1)
        beta = np.linalg.lstsq(phi, y, rcond=None)[0]
        A = np.zeros((d, d))
        A[i, j] = beta[1 + d:]
        A = 0.5 * (A + A.T)
        lam, V = np.linalg.eigh(A)
        A = (V * np.minimum(lam, -1e-6)) @ V.T
    lin = np.linalg.lstsq(np.concatenate([np.ones((n, 1)), theta], 1),
                          y - np.einsum("ni,ij,nj->n", theta, A, theta), rcond=None)[0]
    r = lin[1:]
    Qi = np.linalg.inv(Q)
    h_old = 0.5 * np.linalg.slogdet(2 * np.pi * np.e * Q)[1]
    beta_h = kappa * (h_old - h0) + h0

    def dual(x):
        eta, omg = x
        F = np.linalg.inv(eta * Qi - 2 * A)
        f = eta * Qi @ b + r
        return (eta * eps - omg * beta_h + 0.5 * (
            f @ F @ f - eta * b @ Qi @ b - eta * np.linalg.slogdet(2 * np.pi * Q)[1]
            + (eta + omg) * np.linalg.slogdet(2 * np.pi * (eta + omg) * F)[1]))
    best = min((minimize(dual, x0, bounds=((1e-8, None), (0.0, None)), method="L-BFGS-B",
                         options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000})
                for x0 in ([1.0, 0.0], [10.0, 1.0], [0.1, 0.1])), key=lambda res: res.fun)
    eta, omg = best.x
    F = np.linalg.inv(eta * Qi - 2 * A)
    return F @ (eta * Qi @ b + r), (eta + omg) * F


@pytest.mark.parametrize("kappa,h0", [(0.99, -75.0), (1.0, 5.0)])   # entropy bound off, on
def test_more_is_its_papers_step_on_a_fixed_batch(kappa, h0):
    from mcem_jax.methods.more import MOREConfig, MOREHParams, make_more
    K, H = 40, 10
    alg = make_more(SYN, SYN_POLICY, MOREConfig(rollouts=K, T_max=H))
    hp = MOREHParams(sigma=jnp.array([0.8, 0.3]), env=SYN.make_params(), kl_bound=0.4,
                     entropy_kappa=kappa, entropy_floor=h0)
    state = alg.init(jnp.array([0.5, -1.0]))
    plan = jax.jit(alg.ask)(state, jax.random.key(5), hp)
    theta = np.asarray(plan.theta + plan.eps[:, 0], np.float64)
    # a concave return with noise, as rollouts of a cost would give, any sign, any scale
    rng = np.random.default_rng(6)
    R_ret = -300.0 * ((theta[:, 0] - 1.0) ** 2 + 3 * (theta[:, 1] + 0.5) ** 2) + rng.normal(size=K)
    rewards = np.repeat(R_ret[:, None] / H, H, 1)
    new, metrics = jax.jit(alg.tell)(state, plan, Results(jnp.asarray(rewards, jnp.float32)),
                                     hp)
    Q = np.diag(np.array([0.8, 0.3]) ** 2)
    mu, sigma = numpy_more(theta, R_ret, np.array([0.5, -1.0]), Q, 0.4, kappa, h0)
    np.testing.assert_allclose(np.asarray(new.theta), mu, rtol=5e-3, atol=5e-4)
    L = np.asarray(new.chol, np.float64)
    np.testing.assert_allclose(L @ L.T, sigma, rtol=1e-2, atol=1e-4)
    np.testing.assert_allclose(float(metrics.extra["kl"]), 0.4, rtol=1e-3)
    assert (float(metrics.extra["entropy_omega"]) > 0) == (kappa == 1.0)   # kappa 1: H >= H_old


def test_more_diagonal_surrogate_on_a_pool_is_its_papers_step_on_both_batches():
    """``surrogate = "diag"`` with ``pool = 2``: the first step fits its own batch, the second
    this batch and the last (the pool), each the paper's step with A diagonal (L stays
    diagonal, so parameter space and the whitened coordinates fit the same quadratic)."""
    from mcem_jax.methods.more import MOREConfig, MOREHParams, make_more
    K, H = 12, 5
    alg = make_more(SYN, SYN_POLICY, MOREConfig(rollouts=K, T_max=H, surrogate="diag", pool=2))
    hp = MOREHParams(sigma=jnp.array([0.8, 0.3]), env=SYN.make_params(), kl_bound=0.3,
                     entropy_kappa=0.99, entropy_floor=-75.0)
    state = alg.init(jnp.array([0.5, -1.0]))
    rng = np.random.default_rng(7)
    b, Q = np.array([0.5, -1.0]), np.diag(np.array([0.8, 0.3]) ** 2)
    thetas, rets = [], []
    for it in range(2):
        plan = jax.jit(alg.ask)(state, jax.random.key(20 + it), hp)
        theta = np.asarray(plan.theta + plan.eps[:, 0], np.float64)
        R_ret = -50.0 * ((theta[:, 0] - 1.0) ** 2 + 2 * (theta[:, 1] + 0.5) ** 2) + rng.normal(
            size=K)
        thetas.append(theta)
        rets.append(R_ret)
        state, metrics = jax.jit(alg.tell)(state, plan, Results(jnp.asarray(
            np.repeat(R_ret[:, None] / H, H, 1), jnp.float32)), hp)
        mu, sigma = numpy_more(np.concatenate(thetas), np.concatenate(rets), b, Q, 0.3, 0.99,
                               -75.0, diag=True)
        np.testing.assert_allclose(np.asarray(state.theta), mu, rtol=5e-3, atol=5e-4)
        L = np.asarray(state.chol, np.float64)
        np.testing.assert_allclose(L @ L.T, sigma, rtol=1e-2, atol=1e-5)
        assert np.count_nonzero(L - np.diag(np.diagonal(L))) == 0
        assert int(metrics.extra["usable_rollouts"]) == K
        b, Q = mu, sigma
    np.testing.assert_array_equal(np.asarray(state.pool.good), np.ones(K, bool))
    np.testing.assert_allclose(np.asarray(state.pool.theta), thetas[1], rtol=1e-6)


def test_more_surrogate_defaults_follow_the_policys_size():
    """``"auto"``: the full quadratic where a batch outnumbers its coefficients (the synthetic
    problem, RobBa: today's), else the diagonal one on enough iterations for 1.5 samples a
    coefficient (Swimmer's and HalfCheetah's linear policies)."""
    from mcem_jax.methods.more import MOREConfig, coefficients, resolve
    assert resolve(MOREConfig(rollouts=50), 2) == ("full", 1)
    assert resolve(MOREConfig(rollouts=20), 4) == ("full", 1)
    assert resolve(MOREConfig(rollouts=16), 16) == ("diag", 4)          # 49 of 33 coefficients
    assert resolve(MOREConfig(rollouts=16), 102) == ("diag", 20)
    assert resolve(MOREConfig(rollouts=16, pool=3), 102) == ("diag", 3)
    assert resolve(MOREConfig(rollouts=16, pool=10), 5) == ("full", 10)  # 160 of 21
    assert resolve(MOREConfig(rollouts=16, surrogate="full"), 16) == ("full", 1)
    for d in range(1, 40):
        form, pool = resolve(MOREConfig(rollouts=16), d)
        assert 16 * pool >= coefficients(d, form)


def test_a_sweep_over_the_bound_is_one_program_per_form(monkeypatch):
    """kl_bound is traced: a grid of bounds (and noises) trains as one program per method
    (0, the weighting off, would be another: on or off is static), each point its own numbers."""
    import importlib

    from mcem_jax.experiments.sweep import expand, parse_grid
    from mcem_jax.training.loop import train_grouped
    program = importlib.import_module("mcem_jax.training.program")
    traces, real = [], program.make_step

    def counting(run):
        alg, step = real(run)

        def traced(*a):
            traces.append((run.method.name, run.config.weighting))
            return step(*a)
        return alg, traced
    monkeypatch.setattr(program, "make_step", counting)
    cfg = {"env": {"name": "lqr"}, "policy": {"name": "linear"},
           "algo": {"rollouts": 6, "T_max": 20, "H": 20},
           "train": {"iterations": 3, "seeds": 2, "eval_steps": 20}}
    runs = [r for _, r in expand(cfg, parse_grid(["algo.kl_bound=0.5,1,2",
                                                  "env.noise=0.0,0.01",
                                                  "algo.name=mcem,power"]))]
    results, programs = train_grouped(runs, progress=False)
    assert programs == 2 and len(runs) == 12
    assert sorted(traces) == [("mcem", "step"), ("power", "episode")]
    finals = {tuple(np.asarray(r["theta"])[:, -1].ravel().round(6)) for r in results}
    assert len(finals) == 12                       # every bound and noise its own numbers


@pytest.mark.parametrize("line_search", ["batch", pytest.param("sequential",
                                                              marks=pytest.mark.slow)])
def test_the_weighting_with_a_line_search_learns_the_cost(line_search):
    """PoWER with kl_bound and the line search along its weighted step, on the LQR's cost:
    the search moves (its multiple is not always 1) and the return improves."""
    cfg = EMConfig(algo="power", rollouts=20, T_max=50, weighting="episode",
                   line_search=line_search, ls_rollouts=4, ls_max=4)
    hp = PoWERHParams(sigma=jnp.full(2, 0.5), env=LQR.make_params(), kl_bound=1.0)
    res = train(make_run(LQR, get_policy(LQR, "linear"), cfg, hp, iterations=12, seeds=2,
                         eval_steps=50), progress=False)
    y = np.asarray(res["eval_return"])
    assert np.all(y[:, -1] > y[:, 0] + 0.3 * np.abs(y[:, 0]))
    assert np.any(np.asarray(res["ls_multiple"]) != 1)
    assert np.all(np.asarray(res["kl"]) <= 1.0 + 1e-4) and np.all(res["kl_temperature"] > 0)
