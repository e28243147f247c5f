"""ask/tell: the compiled update split at its rollouts. ``tell`` fed the rewards that the
update's own rollouts earned (flown from the plan's keys) gives the update's ``theta``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flown

from mcem_jax import Results
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.em import EMConfig, EMHParams, make_em

SYN = get_env("synthetic")
SYN_POLICY = get_policy(SYN)
HP = EMHParams(gamma=0.9, delta=0.98, sigma=jnp.array([1.0, 0.5]),
               env=SYN.make_params(noise=0.01))
HP_KL = HP._replace(kl_bound=0.7)


def fly(alg, cfg, state, plan, hp):
    """The plan's rollouts in JAX, step by step, as an outside program would report them."""
    c = cfg.resolved()
    given = {"eps": plan.eps} if c.covariance == "full" else {}   # drawn from L, not sigma
    _, traj = flown(SYN, SYN_POLICY, state.theta, hp.sigma * state.sigma_scale,
                    plan.horizons, plan.keys, hp.env,
                    T_max=c.T_max, per_episode=c.exploration == "episode",
                    rng_block=c.rng_block, trajectory=True, **given)
    return traj


CASES = {
    "mcem": EMConfig(algo="mcem", rollouts=24, T_max=40),
    "power": EMConfig(algo="power", rollouts=24, T_max=40),
    "mcem elite + reuse + adapt": EMConfig(algo="mcem", rollouts=24, T_max=40, elite=6,
                                           reuse=8, variance="adapt"),
    "power episode + blocks": EMConfig(algo="power", rollouts=24, T_max=40,
                                       exploration="episode", rng_block=16, reuse=4, elite=4),
    # the KL-bounded weighting (accel/weighting.py): both forms, with the accelerations
    "mcem kl step + elite + reuse + adapt": EMConfig(algo="mcem", rollouts=24, T_max=40,
                                                     elite=6, reuse=8, variance="adapt",
                                                     weighting="step"),
    "power kl episode + reuse + diag": EMConfig(algo="power", rollouts=24, T_max=40, reuse=4,
                                                weighting="episode", covariance="diag"),
    "reps full covariance": EMConfig(algo="power", rollouts=24, T_max=40, reuse=4,
                                     exploration="episode", weighting="episode",
                                     covariance="full"),
}
FAST = ("mcem elite", "mcem kl", "reps")


@pytest.mark.parametrize("name", [pytest.param(n, marks=[] if n.startswith(FAST) else
                                                [pytest.mark.slow]) for n in CASES])
def test_tell_on_the_updates_own_rollouts_is_the_update(name):
    cfg = CASES[name]
    HP = HP_KL if cfg.weighting else globals()["HP"]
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
        if cfg.covariance == "full":
            np.testing.assert_allclose(np.asarray(got.chol), np.asarray(want.chol), rtol=1e-5,
                                       atol=1e-6)
        assert int(got_metrics.env_steps) == int(want_metrics.env_steps)
        moved.append(not np.allclose(np.asarray(want.theta), np.asarray(state.theta)))
        state = want
    assert any(moved)                     # it learned: the equality is not of a no-op


@pytest.mark.slow
def test_failed_rollouts_are_left_out_and_early_ends_are_masks():
    cfg = EMConfig(algo="power", rollouts=8, T_max=20)
    alg = make_em(SYN, SYN_POLICY, cfg)
    state = alg.init(jnp.array([-4.0, 2.0]))
    plan = jax.jit(alg.ask)(state, jax.random.key(1), HP)
    rewards = jax.random.uniform(jax.random.key(2), (8, 20, 1))
    failed = jnp.zeros(8, bool).at[3].set(True)
    nan_rewards = rewards.at[3].set(jnp.nan)                  # a failed rollout's garbage
    a, ma = jax.jit(alg.tell)(state, plan, Results(nan_rewards, failed=failed), HP)
    keep = np.arange(8) != 3                                  # the same without rollout 3
    plan7 = plan._replace(horizons=plan.horizons[keep], eps=plan.eps[keep], keys=plan.keys[keep])
    alg7 = make_em(SYN, SYN_POLICY, cfg._replace(rollouts=7))
    b, _ = jax.jit(alg7.tell)(state, plan7, Results(rewards[keep]), HP)
    np.testing.assert_allclose(np.asarray(a.theta), np.asarray(b.theta), rtol=1e-6)
    assert int(ma.nonfinite_rollouts) == 1
    # a rollout that ended at step 9 says so with its mask: later rewards do not count
    mask = jnp.arange(20)[None, :] < jnp.full((8, 1), 10)
    c, mc = jax.jit(alg.tell)(state, plan, Results(rewards, mask=mask), HP)
    d, _ = jax.jit(alg.tell)(state, plan,
                             Results(jnp.where(mask[..., None], rewards, 99.0), mask=mask), HP)
    np.testing.assert_allclose(np.asarray(c.theta), np.asarray(d.theta), rtol=1e-6)
    assert int(mc.env_steps) == 80


@pytest.mark.slow
@pytest.mark.parametrize("form", ["batch", "sequential"])
def test_line_search_through_ask_line_and_tell_line_is_the_updates(form):
    """The line search's points and their returns through the same interface: the update's
    own evaluations of them, told back, give the update's theta and multiple."""
    from mcem_jax.core.rollout import evaluate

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


@pytest.mark.parametrize("form", ["batch", pytest.param("sequential", marks=pytest.mark.slow)])
def test_one_iteration_through_the_driver_is_the_update_with_a_line_search(form):
    """mcem_jax.training.driver.iterate (the gymnasium loop's and a session's sequence) against a flyer
    that flies as the compiled update does: its theta and its counts, line search included
    (the batch form's evaluations: every multiple), and step_norm the step taken."""
    from mcem_jax.core.rollout import evaluate
    from mcem_jax.training.driver import iterate

    cfg = EMConfig(algo="mcem", rollouts=16, T_max=30, line_search=form, ls_rollouts=4,
                   ls_max=5)
    alg = make_em(SYN, SYN_POLICY, cfg)
    jitted = alg._replace(**{f: jax.jit(getattr(alg, f))
                             for f in ("ask", "tell", "ask_line", "tell_line")})
    value = jax.jit(lambda th, k: evaluate(SYN, SYN_POLICY, th, k, HP.env, n=4, T=30))

    class Flyer:
        def fly(self, plan, hp):
            return Results(*fly(alg, cfg, state, plan, hp)[3:5])

        def returns(self, line, hp):
            got = [value(p, k) for p, k in zip(line.points, line.keys)]
            return jnp.stack([v for v, _ in got]), sum(int(jnp.sum(st.steps)) for _, st in got)

    state = alg.init(jnp.array([-4.0, 2.0]))
    for i in range(3):
        key = jax.random.fold_in(jax.random.key(3), i)
        want, wm = jax.jit(alg.update)(state, key, HP)
        got, gm = iterate(jitted, state, key, HP, Flyer())
        np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta), rtol=1e-6,
                                   atol=1e-6)
        assert int(gm["ls_multiple"]) == int(wm.extra["ls_multiple"])
        np.testing.assert_allclose(float(gm["step_norm"]), float(wm.step_norm), rtol=1e-5,
                                   atol=1e-7)
        assert int(gm["rollouts"]) == 16 + 6 * 4 and int(gm["ls_rollouts"]) == 6 * 4
        if form == "batch":                 # the compiled update evaluates every multiple too
            assert (int(gm["rollouts"]), int(gm["env_steps"])) == (int(wm.rollouts),
                                                                   int(wm.env_steps))
        else:                               # it stops at the first decrease
            assert int(gm["rollouts"]) >= int(wm.rollouts)
        state = want


# ---------------------------------------------------------------------------------------------
# every method: the gradient methods, finite differences, CEM and evosax's strategies

def _make(name, **algo):
    """A method by its config name on the synthetic problem, with its hyperparameters."""
    from mcem_jax.experiments.config import load_runs

    run = load_runs({"env": {"name": "synthetic", "noise": 0.01},
                               "algo": {"name": name, **algo}})[0]
    return run.method.make(run.env, run.policy, run.config), run.hparams, run.config


def _fly_exploring(plan, hp, per_episode):
    """A gradient method's plan flown as its update flies it (exploration from the keys)."""
    sigma = jnp.broadcast_to(jnp.asarray(hp.sigma, jnp.float32), plan.theta.shape)
    _, traj = flown(SYN, SYN_POLICY, plan.theta, sigma, plan.horizons, plan.keys, hp.env,
                    T_max=int(plan.steps), per_episode=per_episode,
                    trajectory=True)
    np.testing.assert_array_equal(np.asarray(traj.eps),
                                  np.broadcast_to(np.asarray(plan.eps), traj.eps.shape))
    return Results(traj.reward, traj.mask)


def _fly_candidates(plan, hp):
    """A black-box plan flown as a robot would: candidate ``i`` is ``theta + eps[i, 0]``,
    once, without exploration, step by step."""
    from mcem_jax.core.rollout import rollout

    T = int(plan.steps)
    fly = lambda th, k: rollout(SYN, SYN_POLICY, th, jnp.zeros_like(th), jnp.int32(T - 1), k,
                                hp.env, T_max=T, explore=False, trajectory=True)[1]
    traj = jax.vmap(fly)(jnp.asarray(plan.parameters()[:, 0]), plan.keys)
    return Results(traj.reward, traj.mask)


OTHER_METHODS = {
    "reinforce": dict(rollouts=20, H=30, sigma=0.5, lr=0.01),
    "gpomdp episode": dict(name="gpomdp", rollouts=20, H=30, sigma=0.5, lr=0.01,
                           exploration="episode"),
    "enac": dict(rollouts=20, H=30, sigma=0.5, lr=0.3, optimizer="adam"),
    "fd": dict(rollouts=8, H=30, sigma=0.3, lr=0.01),
    "cem": dict(rollouts=20, H=30, sigma=1.0, elite=5, cem_alpha=0.7, cem_noise=0.05),
    "ars": dict(rollouts=16, H=30, sigma=0.3, lr=0.5, top=4),
    "evosax:SimpleES": dict(rollouts=20, H=30, sigma=1.0),
    "evosax:CMA_ES": dict(rollouts=20, H=30, sigma=1.0),
    "more": dict(rollouts=20, H=30, sigma=1.0, kl_bound=0.5),
}


@pytest.mark.parametrize("label", [pytest.param(n, marks=[] if n in ("gpomdp episode", "cem", "ars",
                                                                     "more")
                                                else [pytest.mark.slow])
                                   for n in OTHER_METHODS])
def test_every_method_tell_on_its_updates_rollouts_is_its_update(label):
    algo = dict(OTHER_METHODS[label])
    name = algo.pop("name", label)
    if name.startswith("evosax:"):
        pytest.importorskip("evosax")
    alg, hp, cfg = _make(name, **algo)
    assert alg.ask is not None and alg.tell is not None
    update, ask, tell = jax.jit(alg.update), jax.jit(alg.ask), jax.jit(alg.tell)
    state = alg.init(jnp.array([-4.0, 2.0]))
    black_box = not hasattr(cfg, "exploration") or name == "fd"
    moved = []
    for i in range(3):                     # the optimiser's / strategy's state carries over
        key = jax.random.fold_in(jax.random.key(11), i)
        want, want_metrics = update(state, key, hp)
        plan = ask(state, key, hp)
        assert int(plan.iteration) == i and plan.eps.shape[0] == plan.horizons.shape[0]
        if black_box:
            assert plan.eps.shape[1] == 1 and np.all(np.asarray(plan.horizons) == cfg.T_max - 1)
            results = _fly_candidates(plan, hp)
        else:
            results = _fly_exploring(plan, hp, cfg.exploration == "episode")
        got, got_metrics = tell(state, plan, results, hp)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-5)
            else:
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(got_metrics.env_steps) == int(want_metrics.env_steps)
        np.testing.assert_allclose(float(got_metrics.explore_return),
                                   float(want_metrics.explore_return), rtol=1e-5)
        moved.append(not np.allclose(np.asarray(want.theta), np.asarray(state.theta)))
        state = want
    assert all(moved)


def test_a_black_box_tell_leaves_out_failed_candidates():
    """CEM told that its best candidate failed refits to the others."""
    alg, hp, _ = _make("cem", rollouts=10, H=20, sigma=1.0, elite=3)
    state = alg.init(jnp.array([-4.0, 2.0]))
    plan = jax.jit(alg.ask)(state, jax.random.key(4), hp)
    rewards = jnp.broadcast_to(jnp.arange(10.0)[:, None, None], (10, 20, 1))
    got, metrics = jax.jit(alg.tell)(state, plan, Results(rewards), hp)
    cands = np.asarray(plan.parameters()[:, 0])
    np.testing.assert_allclose(np.asarray(got.theta), cands[7:].mean(0), rtol=1e-5)
    failed = jnp.zeros(10, bool).at[9].set(True)
    got, metrics = jax.jit(alg.tell)(state, plan,
                                     Results(rewards.at[9].set(jnp.nan), failed=failed), hp)
    np.testing.assert_allclose(np.asarray(got.theta), cands[6:9].mean(0), rtol=1e-5)
    assert int(metrics.nonfinite_rollouts) == 1
    # negative rewards are fine for CEM: only the ranking matters
    got, _ = jax.jit(alg.tell)(state, plan, Results(rewards - 100.0), hp)
    np.testing.assert_allclose(np.asarray(got.theta), cands[7:].mean(0), rtol=1e-5)
