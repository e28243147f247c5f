"""Line search, rollout reuse and exploration variance (thesis §2.4; Kober & Peters 2008)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import QUAD_ENV, QuadParams, direct_update, em_stats, flown, reward_to_go

from mcem_jax.core.horizons import geometric_weights, sample_horizons
from mcem_jax.core.policies import linear
from mcem_jax.core.rollout import evaluate
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.accel import reuse, variance
from mcem_jax.methods.accel.line_search import line_search
from mcem_jax.methods.em import EMConfig, EMHParams, m_step, make_em, mstep_weights

QUAD_POLICY = linear(1, 1)
SYN = get_env("synthetic")
SYN_POLICY = get_policy(SYN)


def reference_line_search(R, J):
    """The thesis's sequential search on a table R[j]: (j*, evaluations)."""
    best = 0
    for j in range(1, J + 1):
        if not R[j] > R[best]:
            return best, j + 1
        best = j
    return J, J + 1


def table_value(R):
    """An evaluation that returns R[j] at theta = j (with direction 1 from 0)."""
    R = jnp.asarray(R)
    return lambda th, key: (R[jnp.round(th[0]).astype(jnp.int32)], jnp.int32(7))


# --------------------------------------------------------------------------- line search

@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sequential", "batch"])
def test_line_search_finds_the_known_best_multiple_of_a_quadratic(mode):
    """Return along the step is H / (1 + (j - 3.3)^2): the best multiple is 3."""
    H, n = 20, 4
    params = QuadParams(peak=3.3)

    def value(th, key):
        v, st = evaluate(QUAD_ENV, QUAD_POLICY, th, key, params, n=n, T=H)
        return v, jnp.sum(st.steps)

    res = jax.jit(lambda k: line_search(value, jnp.zeros(1), jnp.ones(1), k, max_multiple=10,
                                        mode=mode))(jax.random.key(0))
    assert int(res.multiple) == 3
    np.testing.assert_allclose(float(res.theta[0]), 3.0)
    np.testing.assert_allclose(float(res.value), H / (1 + 0.3 ** 2), rtol=1e-6)
    np.testing.assert_allclose(float(res.start_value), H / (1 + 3.3 ** 2), rtol=1e-6)
    # sequential: j = 0..4 evaluated (4 is the first non-improvement); batch: all of 0..10
    evals = 5 if mode == "sequential" else 11
    assert int(res.evaluations) == evals
    assert int(res.steps) == evals * n * H
    # the cap: with J = 2 both stop at 2, after evaluating 0, 1, 2
    capped = line_search(value, jnp.zeros(1), jnp.ones(1), jax.random.key(0), max_multiple=2,
                         mode=mode)
    assert int(capped.multiple) == 2 and int(capped.evaluations) == 3


def test_line_search_forms_agree_with_the_sequential_algorithm_on_random_returns():
    rng = np.random.default_rng(1)
    J = 6
    seq = jax.jit(lambda R: line_search(table_value(R), jnp.zeros(1), jnp.ones(1),
                                        jax.random.key(0), max_multiple=J, mode="sequential"))
    bat = jax.jit(lambda R: line_search(table_value(R), jnp.zeros(1), jnp.ones(1),
                                        jax.random.key(0), max_multiple=J, mode="batch"))
    seen = set()
    for _ in range(200):
        # increasing runs of random length, then anything (ties included)
        R = np.round(rng.normal(size=J + 1).cumsum() * rng.choice([1, -1], J + 1), 1)
        want_j, want_evals = reference_line_search(R, J)
        s, b = seq(jnp.asarray(R, jnp.float32)), bat(jnp.asarray(R, jnp.float32))
        assert int(s.multiple) == int(b.multiple) == want_j, R
        assert int(s.evaluations) == want_evals and int(b.evaluations) == J + 1
        assert int(s.steps) == 7 * want_evals
        assert float(s.value) >= float(s.start_value)          # never worse than the start
        seen.add(want_j)
    assert len(seen) >= 4                                      # the cases were varied


def test_sequential_line_search_traces_its_evaluation_once():
    """R(0) is the loop's first evaluation: the rollouts of an evaluation appear once in the
    program (a second copy before the loop doubled the helicopter's compile), and the start
    value is R(0) at theta itself."""
    traced = []

    def value(theta, key):
        traced.append(1)
        return -jnp.sum((theta - 2.0) ** 2), jnp.asarray(3, jnp.int32)

    res = jax.jit(lambda th: line_search(value, th, jnp.ones(1), jax.random.key(0),
                                         max_multiple=5, mode="sequential"))(jnp.zeros(1))
    assert len(traced) == 1
    assert float(res.start_value) == -4.0 and int(res.multiple) == 2
    assert int(res.evaluations) == 4 and int(res.steps) == 12     # j = 0, 1, 2, 3


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sequential", "batch"])
def test_line_search_never_returns_a_point_worse_than_its_start(mode):
    """Noisy synthetic problem: R(j*) >= R(0) by its own evaluation, and R(j*) is that evaluation."""
    params = SYN.make_params(noise=0.03)

    def value(th, key):
        v, st = evaluate(SYN, SYN_POLICY, th, key, params, n=3, T=50)
        return v, jnp.sum(st.steps)

    run = jax.jit(jax.vmap(lambda k, d: line_search(value, jnp.array([-2.0, 1.0]), d, k,
                                                    max_multiple=8, mode=mode)))
    keys = jax.random.split(jax.random.key(3), 64)
    dirs = jax.random.normal(jax.random.key(4), (64, 2))
    res = run(keys, dirs)
    assert np.all(np.asarray(res.value) >= np.asarray(res.start_value))
    again = jax.vmap(lambda th, k, j: value(th, jax.random.fold_in(k, j))[0])(
        res.theta, keys, res.multiple)
    np.testing.assert_allclose(np.asarray(again), np.asarray(res.value), rtol=1e-5)
    assert len(set(np.asarray(res.multiple).tolist())) > 1


@pytest.mark.slow
def test_update_with_line_search_both_forms_pick_the_same_point_and_count_rollouts():
    hp = EMHParams(0.95, 0.99, jnp.ones(2), SYN.make_params(noise=0.01))
    out = {}
    for mode in ("sequential", "batch"):
        alg = make_em(SYN, SYN_POLICY, EMConfig(rollouts=20, T_max=60, line_search=mode,
                                                ls_rollouts=5, ls_max=6))
        state = alg.init(jnp.array([-1.0, 1.0]))
        upd = jax.jit(alg.update)
        rows = []
        for i in range(6):
            state, met = upd(state, jax.random.key(i), hp)
            rows.append((np.asarray(state.theta), int(met["ls_multiple"]),
                         int(met["ls_rollouts"]), int(met["rollouts"])))
        out[mode] = rows
    for (ts, js, ls_, rs), (tb, jb, lb, rb) in zip(out["sequential"], out["batch"]):
        np.testing.assert_allclose(ts, tb, rtol=1e-5)
        assert js == jb
        assert ls_ == 5 * (min(js + 1, 6) + 1) and rs == 20 + ls_
        assert lb == 5 * 7 and rb == 20 + 35
    assert any(j > 1 for _, j, _, _ in out["sequential"])      # the search did go past the EM step


# --------------------------------------------------------------------------- reuse

def _recorded(theta, key, m=6, T=30, noise=0.01, gamma=0.9, delta=0.99):
    """Rollouts of the synthetic problem with their trajectories (float64)."""
    b0, rho = geometric_weights(gamma, delta)
    horizons = sample_horizons(jax.random.fold_in(key, 1), m, delta, T, "renormalise")
    stats, traj = flown(SYN, SYN_POLICY, theta, jnp.ones(2), horizons, jax.random.split(key, m),
                        SYN.make_params(noise=noise),
                        em_stats(SYN, SYN_POLICY, b0, rho, jnp.result_type(theta), True),
                        T_max=T, trajectory=True)
    b = np.asarray(b0 * rho ** np.arange(T))
    return stats, traj, horizons, b


@pytest.mark.slow
def test_a_stored_rollout_contributes_theta_old_plus_eps_minus_theta_now():
    with jax.enable_x64(True):
        theta_old, theta_now = jnp.array([-3.0, 1.5]), jnp.array([-4.0, 2.5])
        stats, traj, h, b = _recorded(theta_old, jax.random.key(0))
        moved = reuse.recentre(stats, jnp.broadcast_to(theta_old, (6, 2)), theta_now, (0, 0))
        eps_now = np.asarray(traj.eps) + np.asarray(theta_old - theta_now)     # (m, T, d)
        Q = reward_to_go(traj.reward[..., 0], h, b)
        np.testing.assert_allclose(np.asarray(moved.num), np.einsum("mt,mtd->md", Q, eps_now),
                                   rtol=1e-10)
        np.testing.assert_allclose(np.asarray(moved.num2), np.einsum("mt,mtd->md", Q, eps_now ** 2),
                                   rtol=1e-10)
        got, _ = m_step(theta_now, moved, h, elite=0, elite_rule="per_step", channel_of_param=(0, 0))
        want = direct_update(theta_now, eps_now, traj.reward[..., 0], h, b)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10)


@pytest.mark.slow
def test_buffer_holding_the_current_rollouts_gives_the_plain_update():
    with jax.enable_x64(True):
        theta = jnp.array([-3.0, 1.5])
        stats, _, h, _ = _recorded(theta, jax.random.key(1))
        plain, _ = m_step(theta, stats, h, elite=0, elite_rule="per_step", channel_of_param=(0, 0))
        buf = reuse.Buffer(stats, jnp.broadcast_to(theta, (6, 2)), h, jnp.ones(6, bool))
        centred, pooled = reuse.pool(stats, h, theta, buf, (0, 0))
        both, _ = m_step(theta, centred, pooled.horizon, elite=0, elite_rule="per_step",
                         channel_of_param=(0, 0), valid=pooled.valid)
        np.testing.assert_allclose(np.asarray(both), np.asarray(plain), rtol=1e-12)
        # an empty buffer changes nothing either
        centred, pooled = reuse.pool(stats, h, theta, reuse.empty(4, 2, 1, theta.dtype), (0, 0))
        alone, info = m_step(theta, centred, pooled.horizon, elite=0, elite_rule="per_step",
                             channel_of_param=(0, 0), valid=pooled.valid)
        np.testing.assert_allclose(np.asarray(alone), np.asarray(plain), rtol=1e-12)
        assert int(info["nonfinite_rollouts"]) == 0     # empty slots are not "bad rollouts"


@pytest.mark.slow
@pytest.mark.parametrize("extra", [{}, {"elite": 3}, {"elite": 3, "line_search": "batch"}])
def test_first_update_with_reuse_equals_the_update_without(extra):
    hp = EMHParams(0.95, 0.99, jnp.ones(2), SYN.make_params(noise=0.01))
    cfg = EMConfig(rollouts=12, T_max=40, **extra)
    a, b = make_em(SYN, SYN_POLICY, cfg), make_em(SYN, SYN_POLICY, cfg._replace(reuse=5))
    theta0 = jnp.array([-1.0, 1.0])
    sa, _ = jax.jit(a.update)(a.init(theta0), jax.random.key(2), hp)
    sb, mb = jax.jit(b.update)(b.init(theta0), jax.random.key(2), hp)
    np.testing.assert_allclose(np.asarray(sa.theta), np.asarray(sb.theta), rtol=1e-6)
    assert int(mb["buffer_fill"]) == 5


@pytest.mark.slow
def test_buffer_keeps_the_best_rollouts_of_all_iterations():
    """PoWER (fixed horizon, so the scores are returns): after each update the buffer holds
    the N best of every rollout run so far, stored with the theta they ran under."""
    m, H, N = 8, 30, 5
    hp = EMHParams(0.95, 0.99, jnp.ones(2), SYN.make_params(noise=0.01))
    cfg = EMConfig(algo="power", rollouts=m, T_max=H, reuse=N)
    alg = make_em(SYN, SYN_POLICY, cfg)
    state = alg.init(jnp.array([-1.0, 1.0]))
    seen = []          # (return, theta it ran under)
    for i in range(4):
        key = jax.random.key(10 + i)
        _, k_r = jax.random.split(key)
        stats, _ = flown(SYN, SYN_POLICY, state.theta, jnp.ones(2), jnp.full((m,), H - 1),
                         jax.random.split(k_r, m), hp.env,
                         T_max=H, rng_block=cfg.resolved().rng_block)
        seen += [(float(r), np.asarray(state.theta)) for r in np.asarray(stats.ret[:, 0])]
        state, _ = jax.jit(alg.update)(state, key, hp)
        best = sorted(seen, key=lambda x: -x[0])[:N]
        got = sorted(zip(np.asarray(state.buffer.stats.ret[:, 0]), np.asarray(state.buffer.theta)),
                     key=lambda x: -x[0])
        np.testing.assert_allclose([r for r, _ in got], [r for r, _ in best], rtol=1e-5)
        np.testing.assert_allclose(np.stack([t for _, t in got]), np.stack([t for _, t in best]))
    assert len({t.tobytes() for _, t in got}) > 1       # the buffer spans several iterations


# --------------------------------------------------------------------------- variance

@pytest.mark.slow
def test_adapted_sigma_is_the_weighted_second_moment_clipped_to_its_band():
    with jax.enable_x64(True):
        theta = jnp.array([-3.0, 1.5])
        stats, traj, h, b = _recorded(theta, jax.random.key(5))
        w, usable = mstep_weights(stats, h, elite=0, elite_rule="per_step")
        sigma0 = jnp.array([1.0, 1.0])
        Q = reward_to_go(traj.reward[..., 0], h, b)
        wi = 1.0 / (np.asarray(h) + 1)
        e = np.asarray(traj.eps)
        want_var = (np.einsum("m,mt,mtd->d", wi, Q, e ** 2) / np.einsum("m,mt->", wi, Q))
        for band, want in [((0.01, 100.0), np.sqrt(want_var)),
                           ((0.95, 1.05), np.clip(np.sqrt(want_var), 0.95, 1.05))]:
            got = variance.next_scale("adapt", jnp.ones(2), jnp.int32(1), sigma0, w, stats.num2,
                                      stats.den, (0, 0), 1.0, band)
            np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10)
        sched = variance.next_scale("schedule", jnp.ones(2), jnp.int32(3), sigma0, w, stats.num2,
                                    stats.den, (0, 0), 0.5, (0.2, 1.0))
        np.testing.assert_allclose(np.asarray(sched), [0.2, 0.2])        # 0.5^3 = 0.125 -> 0.2


@pytest.mark.slow
def test_variance_adaptation_stays_in_band_in_one_compiled_update():
    """Adaptation, reuse, elite and line search: one trace for every traced value, scale in band."""
    cfg = EMConfig(rollouts=16, T_max=30, elite=4, reuse=4, variance="adapt",
                   line_search="sequential", ls_rollouts=3, ls_max=4)
    alg = make_em(SYN, SYN_POLICY, cfg)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def update(state, key, hp):
        return alg.update(state, key, hp)

    bands = [(0.5, 1.5), (0.9, 1.1), (0.2, 1.0)]
    for i, (lo, hi) in enumerate(bands):
        hp = EMHParams(jnp.float32(0.95), jnp.float32(0.99), jnp.full((2,), 1.0 + i, jnp.float32),
                       jax.tree.map(jnp.float32, SYN.make_params(noise=0.01)),
                       sigma_decay=jnp.float32(1.0), sigma_band=jnp.array([lo, hi], jnp.float32))
        state = alg.init(jnp.array([-1.0, 1.0]))
        scales = []
        for k in range(8):
            state, met = update(state, jax.random.key(k), hp)
            scales.append(np.asarray(state.sigma_scale))
            np.testing.assert_allclose(float(met["sigma"]),
                                       float(np.mean((1.0 + i) * (scales[-2] if k else 1.0))),
                                       rtol=1e-6)
        scales = np.stack(scales)
        assert np.all(scales >= lo - 1e-6) and np.all(scales <= hi + 1e-6)
        assert np.ptp(scales) > 1e-3                             # it does adapt
    # and a sweep over the band is a vmap of the same function
    hps = EMHParams(jnp.full((3,), 0.95), jnp.full((3,), 0.99), jnp.ones((3, 2)),
                    jax.tree.map(lambda v: jnp.full((3,), v), SYN.make_params(noise=0.01)),
                    sigma_decay=jnp.ones(3), sigma_band=jnp.array(bands))
    new, _ = jax.jit(jax.vmap(alg.update, in_axes=(None, None, 0)))(
        alg.init(jnp.array([-1.0, 1.0])), jax.random.key(0), hps)
    lo, hi = np.array(bands).T
    assert np.all(np.asarray(new.sigma_scale) >= lo[:, None] - 1e-6)
    assert np.all(np.asarray(new.sigma_scale) <= hi[:, None] + 1e-6)


# --------------------------------------------------------------------------- ranking scores

def test_detrended_scores_remove_the_horizons_linear_trend():
    from mcem_jax.methods.accel.elite import scores

    n = jnp.array([5.0, 10, 20, 40, 80])
    h = (n - 1).astype(jnp.int32)
    finite = jnp.ones(5, bool)
    # reward per step growing with the length exactly: every rollout is as good as its length
    ret = (0.2 + 0.01 * n) * n
    s = scores(ret[:, None], h, finite, "detrended")[:, 0]
    np.testing.assert_allclose(np.asarray(s), np.full(5, float(s[0])), rtol=1e-5)
    per_step = scores(ret[:, None], h, finite, "per_step")[:, 0]
    assert int(jnp.argmax(per_step)) == 4                   # per step favours the longest
    # one rollout above the trend is the best, whatever its length
    better = ret.at[1].add(0.5 * n[1])
    s = scores(better[:, None], h, finite, "detrended")[:, 0]
    assert int(jnp.argmax(s)) == 1
    # a rollout that may not be ranked neither counts in the fit nor scores
    s_drop = scores(better.at[3].set(jnp.nan)[:, None], h, finite.at[3].set(False), "detrended")
    assert float(s_drop[3, 0]) == -np.inf and int(jnp.argmax(s_drop[:, 0])) == 1
    # one horizon for all: the per-step (and the return's) ranking
    same = jnp.full(5, 29, jnp.int32)
    r = jnp.array([3.0, 1.0, 4.0, 1.5, 9.0])[:, None]
    np.testing.assert_allclose(np.asarray(scores(r, same, finite, "detrended")),
                               np.asarray(scores(r, same, finite, "per_step")), rtol=1e-6)
