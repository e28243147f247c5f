"""The helicopter reproduces the original simulator's recorded trajectories (tests/data/golden)."""

import functools
import gzip
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.envs.helicopter import (CRASH_COST, HELICOPTER, HelicopterParams, HeliState,
                                      step_with_gusts)

GOLDEN = Path(__file__).resolve().parent / "data" / "golden" / "helicopter"
FILES = ["calm", "windy", "crash_open_loop", "crash_kick"]


def test_golden_files_present():
    """The recorded trajectories are part of the repository: a missing file fails, never skips."""
    missing = [n for n in FILES if not (GOLDEN / f"{n}.json.gz").is_file()]
    assert not missing, f"golden trajectories missing from {GOLDEN}: {missing}"


def load(name):
    with gzip.open(GOLDEN / f"{name}.json.gz") as f:
        d = json.load(f)
    steps = d["steps"]
    arr = lambda key: np.array([s[key] for s in steps], np.float64)
    return dict(wind=d["wind"], gain=d["gain"], kick=d["kick"], t=np.array([s["t"] for s in steps]), state=arr("state"),
                next_state=arr("next_state"), obs=arr("obs"), next_obs=arr("next_obs"),
                action=arr("action"), gusts=arr("gust_normals"), reward=arr("reward"),
                terminal=np.array([s["terminal"] for s in steps]))


ROWS = 500     # every file's steps padded to the longest: one program per precision


@functools.partial(jax.jit, static_argnames="dtype")
def _one_step_each(state, t, action, gusts, wind, dtype):
    def f(state, t, action, gusts):
        s = HeliState.from_vector(state.astype(dtype), steps=t)
        ns, obs, r, done = step_with_gusts(s, action.astype(dtype), gusts.astype(dtype),
                                           HelicopterParams(wind[0], wind[1]))
        return ns.vector(), obs, r[0], done
    return jax.vmap(f)(state, t, action, gusts)


def one_step_all(g, dtype):
    """Every recorded step fed its recorded state, action and gusts, as one vmapped call (the
    rows padded with the last one to :data:`ROWS`, the wind traced, so every file runs the
    same program)."""
    n = len(g["t"])
    assert n <= ROWS, f"a golden file of {n} steps: raise ROWS"
    pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[-1:], ROWS - n, axis=0)]))
    out = _one_step_each(pad(g["state"]), pad(g["t"]), pad(g["action"]), pad(g["gusts"]),
                         jnp.asarray(g["wind"], dtype), dtype=dtype)
    return jax.tree.map(lambda a: a[:n], out)


def assert_close(got, want, rtol, atol, what):
    got, want = np.asarray(got, np.float64), np.asarray(want)
    bad = np.abs(got - want) > np.maximum(atol, rtol * np.abs(want))
    assert not bad.any(), (f"{what}: {bad.sum()} values off, first at {np.argwhere(bad)[0]}: "
                           f"{got[bad][0]!r} vs {want[bad][0]!r}")


# float64: 1e-9 relative or 1e-12 absolute; float32: 1e-4 relative, with an absolute floor
# for values that are ~0 in float32.
PRECISIONS = {"float64": (jnp.float64, True, 1e-9, 1e-12), "float32": (jnp.float32, False, 1e-4, 1e-6)}


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("name", FILES)
def test_every_golden_step(name, precision):
    dtype, x64, rtol, atol = PRECISIONS[precision]
    g = load(name)
    with jax.enable_x64(x64):
        state, obs, reward, done = one_step_all(g, dtype)
        assert state.dtype == dtype
    assert_close(state, g["next_state"], rtol, atol, "next state")
    assert_close(obs, g["next_obs"], rtol, atol, "next observation")
    assert_close(reward, g["reward"], rtol, atol, "reward")
    np.testing.assert_array_equal(np.asarray(done), g["terminal"])


@pytest.mark.parametrize("name", FILES)
def test_whole_trajectory_replayed_from_the_first_state(name):
    g = load(name)
    with jax.enable_x64(True):
        params = HelicopterParams(*g["wind"])

        def body(state, inputs):
            action, gusts = inputs
            state, obs, r, done = step_with_gusts(state, action, gusts, params)
            return state, (state.vector(), r[0], done)

        first = HeliState.from_vector(jnp.asarray(g["state"][0]), steps=0)
        _, (states, rewards, done) = jax.jit(lambda s: jax.lax.scan(
            body, s, (jnp.asarray(g["action"]), jnp.asarray(g["gusts"]))))(first)
    n = len(g["t"])
    assert n >= 300 or g["terminal"][-1]           # the calm files are 500 steps long
    assert_close(states, g["next_state"], 1e-6, 1e-6, "replayed state")
    np.testing.assert_array_equal(np.asarray(done), g["terminal"])
    assert_close(rewards, g["reward"], 1e-6, 1e-6, "replayed reward")


def test_crash_penalty_counts_the_remaining_steps():
    g = load("crash_kick")
    steps_taken = g["t"][-1] + 1
    assert g["terminal"][-1] and not g["terminal"][:-1].any()
    np.testing.assert_allclose(g["reward"][-1], -CRASH_COST * (6000 - steps_taken), rtol=1e-12)


def test_the_6000th_step_ends_the_episode_with_zero_reward():
    state, _ = HELICOPTER.reset(jax.random.key(0), HelicopterParams())
    state = state._replace(steps=jnp.asarray(5999, jnp.int32))
    hover = jnp.array([0.0, 0.0, 0.0, 0.23])
    _, _, r, done = HELICOPTER.step(state, hover, jax.random.key(1), HelicopterParams())
    assert bool(done) and float(r[0]) == 0.0
    _, _, r, done = HELICOPTER.step(state._replace(steps=jnp.asarray(10, jnp.int32)), hover,
                                    jax.random.key(1), HelicopterParams())
    assert not bool(done) and -1.0 < float(r[0]) < 0.0


def test_wind_is_a_traced_parameter_and_checked():
    state, _ = HELICOPTER.reset(jax.random.key(0), HelicopterParams())
    f = jax.jit(jax.vmap(HELICOPTER.step, in_axes=(None, None, None, 0)))
    winds = HelicopterParams(jnp.array([0.0, 3.0]), jnp.array([0.0, -2.0]), jnp.ones(2), jnp.ones(2))
    ns, _, _, _ = f(state, jnp.zeros(4), jax.random.key(1), winds)
    assert not np.allclose(np.asarray(ns.vel[0]), np.asarray(ns.vel[1]))
    with pytest.raises(ValueError, match="wind_north"):
        HELICOPTER.make_params(wind_north=6.0)


def test_block_policy_is_the_controller_that_flew_the_golden_episodes():
    """The golden actions are the weak baseline (feedback weights x gain, trims unscaled) plus
    N(0, kick^2): the residuals have the kick's spread, and regressing each action on its
    block's features recovers the weights with the right signs."""
    from mcem_jax.core.policies import HELICOPTER_BASELINE, helicopter_blocks

    pol = helicopter_blocks()
    W = np.asarray(HELICOPTER_BASELINE)
    obs, act = [], []
    for name in ("calm", "windy", "crash_open_loop"):
        g = load(name)
        theta = np.concatenate([W[:9] * g["gain"], W[9:]])
        o, a = g["obs"], g["action"]
        with jax.enable_x64(True):
            res = a - np.asarray(jax.vmap(lambda x: pol.apply(jnp.asarray(theta), x))(jnp.asarray(o)))
        np.testing.assert_allclose(res.std(0), g["kick"], rtol=0.15, atol=1e-12)
        assert np.all(np.abs(res.mean(0)) < 3 * g["kick"] / np.sqrt(len(o)) + 1e-12)
        if g["gain"] == 1.0:
            obs.append(o), act.append(a)
    o, a = np.concatenate(obs), np.concatenate(act)
    u, v, w, x, y, z = o[:, :6].T
    qx, qy, qz = o[:, 9:12].T
    fits = {0: ([-y, -v, -qx], [0, 2, 1], 9), 1: ([-x, -u, qy], [3, 5, 4], 10),
            2: ([-qz], [6], None), 3: ([z, w], [7, 8], 11)}
    for k, (cols, idx, trim) in fits.items():
        X = np.stack(cols + ([np.ones_like(u)] if trim is not None else []), 1)
        c, *_ = np.linalg.lstsq(X, a[:, k], rcond=None)
        np.testing.assert_allclose(c[:len(idx)], W[idx], rtol=0.5)      # signs and sizes
    assert pol.num_channels == 4


@pytest.mark.slow
def test_reward_channels_score_and_crash_masking():
    """Channels are the thesis's non-negative rewards, 0 on the crash step; evaluation scores
    with the competition reward; nothing after the crash is counted."""
    from mcem_jax.core.policies import helicopter_blocks
    from mcem_jax.core.rollout import rollout
    from mcem_jax.envs.helicopter import (HELICOPTER_CHANNELS, HELICOPTER_EXPCOST, channel_rewards,
                                          observe)
    from mcem_jax.experiments.evaluation import flights

    with jax.enable_x64(True):
        s = HeliState.from_vector(np.r_[0.3, -0.2, 0.1, 1.0, -2.0, 0.5, 0.1, 0.2, -0.3,
                                        0.05, -0.04, 0.03, np.sqrt(1 - 0.05**2 - 0.04**2 - 0.03**2),
                                        np.zeros(6)], steps=10)
        o = np.asarray(observe(s))
        e = lambda i: np.exp(-o[i] ** 2)
        want = [e(3) + e(0) + e(10), e(4) + e(1) + e(9), e(5) + e(2), e(11)]
        np.testing.assert_allclose(np.asarray(channel_rewards(s)), want, rtol=1e-12)
        assert np.all(np.asarray(channel_rewards(s._replace(crashed=jnp.array(True)))) == 0)

        # theta = 0: no collective trim, so it falls: |velocity| > 5 m/s after a few steps
        pol = helicopter_blocks()
        params = HELICOPTER_CHANNELS.make_params()
        T = 300
        stats, traj = rollout(HELICOPTER, helicopter_blocks(False), jnp.zeros(12), jnp.zeros(12),
                              jnp.int32(T - 1), jax.random.key(0), params, T_max=T,
                              explore=False, trajectory=True)
        crash = int(stats.steps)
        assert 2 < crash < T and np.all(np.asarray(traj.mask)[:crash]) and not np.any(np.asarray(traj.mask)[crash:])
        comp = np.asarray(traj.reward)[:crash, 0]
        assert comp[-1] == pytest.approx(-CRASH_COST * (6000 - crash), rel=1e-12)
        np.testing.assert_allclose(float(stats.score), comp.sum(), rtol=1e-12)
        # the channel env: same flight, rewards >= 0, 0 on the crash step, same score
        stats_c, traj_c = rollout(HELICOPTER_CHANNELS, pol, jnp.zeros(12), jnp.zeros(12),
                                  jnp.int32(T - 1), jax.random.key(0), params, T_max=T,
                                  explore=False, trajectory=True)
        r = np.asarray(traj_c.reward)
        assert int(stats_c.steps) == crash and np.all(r[:crash] >= 0) and np.all(r[crash - 1] == 0)
        np.testing.assert_allclose(np.asarray(stats_c.ret), r[:crash].sum(0), rtol=1e-12)
        np.testing.assert_allclose(float(stats_c.score), float(stats.score), rtol=1e-12)
        f = flights(HELICOPTER_CHANNELS, pol, jnp.zeros(12), jax.random.key(0), params, n=3, T=T)
        assert np.all(np.asarray(f.crashed)) and f.summary()["crashes"] == 3
        # exp(-cost): one non-negative channel
        _, _, rew, _ = HELICOPTER_EXPCOST.step(*HELICOPTER_EXPCOST.reset(jax.random.key(0), params)[:1],
                                               jnp.zeros(4), jax.random.key(1), params)
        assert rew.shape == (1,) and 0 < float(rew[0]) <= 1


@pytest.mark.slow
def test_helicopter_configs_start_at_the_baseline_and_refuse_negative_rewards():
    from mcem_jax.core.policies import HELICOPTER_BASELINE
    from mcem_jax.experiments.config import load_runs
    from mcem_jax.training.loop import TrainingError, train

    cfg = {"env": {"name": "helicopter_channels"},
           "algo": {"rollouts": 4, "T_max": 20, "sigma": 0.01},
           "train": {"iterations": 1, "seeds": 1, "eval_rollouts": 2, "eval_steps": 20}}
    run = load_runs(cfg)[0]
    np.testing.assert_allclose(run.theta0, HELICOPTER_BASELINE)
    assert run.policy.num_channels == 4 and run.env.num_rewards == 4
    res = train(run, progress=False)
    assert np.all(np.isfinite(res["theta"])) and res["eval_return"][0, 0] < 0   # competition score
    cfg["env"]["name"] = "helicopter"            # the raw competition reward is negative
    with pytest.raises(TrainingError, match="negative reward"):
        train(load_runs(cfg)[0], progress=False)


def test_crash_heavy_learning_keeps_theta_finite_and_counts_nothing_after_crashes():
    """Exploration so large that most rollouts crash within a few steps: the update stays finite,
    no rollout is non-finite, and the steps counted stop at each crash."""
    from mcem_jax.core.policies import HELICOPTER_BASELINE, helicopter_blocks
    from mcem_jax.envs.helicopter import HELICOPTER_CHANNELS
    from mcem_jax.methods.em import EMConfig, EMHParams, make_em

    alg = make_em(HELICOPTER_CHANNELS, helicopter_blocks(),
                  EMConfig(rollouts=16, T_max=60, elite=4))
    hp = EMHParams(0.95, 0.99, jnp.full((12,), 0.5), HELICOPTER_CHANNELS.make_params())
    state = alg.init(jnp.asarray(HELICOPTER_BASELINE))
    update = jax.jit(alg.update)
    for i in range(3):
        state, m = update(state, jax.random.key(i), hp)
        assert np.all(np.isfinite(np.asarray(state.theta)))
        assert int(m["nonfinite_rollouts"]) == 0 and not bool(m["negative_reward"])
    # with this much exploration most rollouts end early (crash), well before their horizon
    assert int(m["env_steps"]) < 0.5 * float(m["mean_horizon"]) * 16
