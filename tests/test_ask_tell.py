"""ask/tell: the compiled update split at its rollouts. ``tell`` fed the rewards that the
update's own rollouts earned (flown from the plan's keys) gives the update's ``theta``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.algorithms.em import EMConfig, EMHParams, make_em
from mcem_jax import Results
from mcem_jax.registry import get_env, get_policy
from mcem_jax.rollout import rollouts

SYN = get_env("synthetic")
SYN_POLICY = get_policy(SYN)
HP = EMHParams(gamma=0.9, delta=0.98, sigma=jnp.array([1.0, 0.5]),
               env=SYN.make_params(noise=0.01))


def fly(alg, cfg, state, plan, hp):
    """The plan's rollouts in JAX, step by step, as an outside program would report them."""
    c = cfg.resolved()
    _, traj = rollouts(SYN, SYN_POLICY, state.theta, hp.sigma * state.sigma_scale,
                       plan.horizons, plan.keys, hp.env, jnp.float32(1.0), jnp.float32(1.0),
                       T_max=c.T_max, per_episode=c.exploration == "episode",
                       rng_block=c.rng_block, trajectory=True)
    return traj


CASES = {
    "mcem": EMConfig(algo="mcem", rollouts=24, T_max=40),
    "power": EMConfig(algo="power", rollouts=24, T_max=40),
    "mcem elite + reuse + adapt": EMConfig(algo="mcem", rollouts=24, T_max=40, elite=6,
                                           reuse=8, variance="adapt"),
    "power episode + blocks": EMConfig(algo="power", rollouts=24, T_max=40,
                                       exploration="episode", rng_block=16, reuse=4, elite=4),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=[] if n.startswith("mcem elite") else
                                                [pytest.mark.slow]) for n in CASES])
def test_tell_on_the_updates_own_rollouts_is_the_update(name):
    cfg = CASES[name]
    alg = make_em(SYN, SYN_POLICY, cfg)
    update, ask, tell = jax.jit(alg.update), jax.jit(alg.ask), jax.jit(alg.tell)
    state = alg.init(jnp.array([-4.0, 2.0]))
    moved = []
    for i in range(4):                    # several iterations: the buffer and scale carry over
        key = jax.random.fold_in(jax.random.key(7), i)
        want, want_metrics = update(state, key, HP)
        plan = ask(state, key, HP)
        traj = fly(alg, cfg, state, plan, HP)
        np.testing.assert_array_equal(np.asarray(traj.eps),                # the plan's draws
                                      np.broadcast_to(np.asarray(plan.eps), traj.eps.shape))
        got, got_metrics = tell(state, plan, Results(traj.reward, traj.mask), HP)
        np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta), rtol=1e-6,
                                   atol=1e-6)
        np.testing.assert_allclose(np.asarray(got.sigma_scale), np.asarray(want.sigma_scale),
                                   rtol=1e-6)
        assert int(got_metrics.env_steps) == int(want_metrics.env_steps)
        moved.append(not np.allclose(np.asarray(want.theta), np.asarray(state.theta)))
        state = want
    assert any(moved)                     # it learned: the equality is not of a no-op


@pytest.mark.slow
def test_failed_rollouts_are_left_out_and_early_ends_are_masks():
    cfg = EMConfig(algo="power", rollouts=8, T_max=20)
    alg = make_em(SYN, SYN_POLICY, cfg)
    state = alg.init(jnp.array([-4.0, 2.0]))
    plan = alg.ask(state, jax.random.key(1), HP)
    rewards = jax.random.uniform(jax.random.key(2), (8, 20, 1))
    failed = jnp.zeros(8, bool).at[3].set(True)
    nan_rewards = rewards.at[3].set(jnp.nan)                  # a failed rollout's garbage
    a, ma = alg.tell(state, plan, Results(nan_rewards, failed=failed), HP)
    keep = np.arange(8) != 3                                  # the same without rollout 3
    plan7 = plan._replace(horizons=plan.horizons[keep], eps=plan.eps[keep], keys=plan.keys[keep])
    alg7 = make_em(SYN, SYN_POLICY, cfg._replace(rollouts=7))
    b, _ = alg7.tell(state, plan7, Results(rewards[keep]), HP)
    np.testing.assert_allclose(np.asarray(a.theta), np.asarray(b.theta), rtol=1e-6)
    assert int(ma.nonfinite_rollouts) == 1
    # a rollout that ended at step 9 says so with its mask: later rewards do not count
    mask = jnp.arange(20)[None, :] < jnp.full((8, 1), 10)
    c, mc = alg.tell(state, plan, Results(rewards, mask=mask), HP)
    d, _ = alg.tell(state, plan, Results(jnp.where(mask[..., None], rewards, 99.0), mask=mask),
                    HP)
    np.testing.assert_allclose(np.asarray(c.theta), np.asarray(d.theta), rtol=1e-6)
    assert int(mc.env_steps) == 80


@pytest.mark.slow
@pytest.mark.parametrize("form", ["batch", "sequential"])
def test_line_search_through_ask_line_and_tell_line_is_the_updates(form):
    """The line search's points and their returns through the same interface: the update's
    own evaluations of them, told back, give the update's theta and multiple."""
    from mcem_jax.rollout import evaluate

    cfg = EMConfig(algo="mcem", rollouts=16, T_max=30, line_search=form, ls_rollouts=4,
                   ls_max=5, elite=4)
    alg = make_em(SYN, SYN_POLICY, cfg)
    update, ask, tell = jax.jit(alg.update), jax.jit(alg.ask), jax.jit(alg.tell)
    ask_line, tell_line = jax.jit(alg.ask_line), jax.jit(alg.tell_line)
    value = jax.jit(lambda th, k: evaluate(SYN, SYN_POLICY, th, k, HP.env, n=4, T=30)[0])
    state = alg.init(jnp.array([-4.0, 2.0]))
    multiples = []
    for i in range(4):
        key = jax.random.fold_in(jax.random.key(3), i)
        want, want_metrics = update(state, key, HP)
        plan = ask(state, key, HP)
        told, _ = tell(state, plan, Results(*fly(alg, cfg, state, plan, HP)[3:5]), HP)
        line = ask_line(state, told, key, HP)
        assert line.points.shape == (6, 2) and line.rollouts == 4 and line.steps == 30
        returns = jnp.stack([value(p, k) for p, k in zip(line.points, line.keys)])
        got, extra = tell_line(state, told, line, returns, HP)
        np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta), rtol=1e-6,
                                   atol=1e-6)
        assert int(extra["ls_multiple"]) == int(want_metrics.extra["ls_multiple"])
        multiples.append(int(extra["ls_multiple"]))
        state = want
    assert max(multiples) > 0            # the search moved somewhere: not a no-op equality
