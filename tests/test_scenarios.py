"""Shared scenarios and the CVaR over them (``env.randomize.scenarios``, ``algo.cvar``;
mcem_jax/core/scenarios.py, mcem_jax/methods/accel/scenarios.py): rollouts on one scenario
differ only by their exploration, ask/tell is still the update, a return is judged within its
model, the CVaR keeps the worst scenarios, fixed scenarios stay, bad input is one line."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import flown

from mcem_jax import Results
from mcem_jax.core import scenarios
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.methods.em import as_em_config

M, T = 16, 20


def lqr_run(algo: dict, randomize: dict | None = None, **train):
    """A run of the LQR plant with its actuator gain drawn (``randomize``'s extra keys)."""
    env = {"name": "lqr", "control_cost": 0.01}
    if randomize is not None:
        env["randomize"] = {"gain": {"uniform": [0.2, 1.8]}, **randomize}
    return load_runs({"env": env, "policy": {"name": "linear"},
                      "algo": {"rollouts": M, "sigma": 1.0, **algo},
                      "train": {"iterations": 3, "seeds": 1, **train}})[0]


def fly(run, plan, hp, state=None):
    """A plan's rollouts flown in JAX as a program outside would report them (per step): an
    EM plan's (``state`` given) drawing its exploration as the update does, in blocks; a
    black-box plan's with its candidates' offsets."""
    if state is None:
        explore = dict(eps=plan.eps, sigma=jnp.zeros_like(plan.theta))
    else:
        cfg = as_em_config(run.config).resolved()
        explore = dict(sigma=hp.sigma * state.sigma_scale, rng_block=cfg.rng_block,
                       per_episode=cfg.exploration == "episode")
    sigma = explore.pop("sigma")
    _, traj = flown(run.env, run.policy, plan.theta, sigma, plan.horizons, plan.keys,
                    hp.env, T_max=int(plan.steps), trajectory=True,
                    scenario=plan.scenario_keys, **explore)
    return Results(traj.reward, traj.mask)


@pytest.mark.parametrize("block", [pytest.param(0, marks=pytest.mark.slow), 8])
def test_rollouts_on_one_scenario_differ_only_by_their_exploration(block):
    run = lqr_run({"name": "power"}, {})
    params, env, policy = run.hparams.env, run.env, run.policy
    theta = jnp.array([-1.0, -1.5])
    sigma = jnp.full((2,), 0.5)
    own = jax.random.split(jax.random.key(1), 6)
    s = jax.random.split(jax.random.key(2), 2)
    shared = jnp.stack([s[0]] * 3 + [s[1]] * 3)
    h = jnp.full((6,), T - 1, jnp.int32)
    flat = lambda explore, **kw: flown(env, policy, theta, sigma, h, own, params, T_max=T,
                                       explore=explore, rng_block=block, **kw)[0].ret[:, 0]
    quiet = np.asarray(flat(False, scenario=shared))
    assert np.all(quiet[:3] == quiet[0]) and np.all(quiet[3:] == quiet[3])
    assert quiet[0] != quiet[3]                      # two models, two noises
    # a rollout on scenario s without exploration is the rollout whose own key is s
    alone = flown(env, policy, theta, sigma, h, shared, params, T_max=T, explore=False,
                  rng_block=block)[0].ret[:, 0]
    np.testing.assert_array_equal(quiet, np.asarray(alone))
    explored = np.asarray(flat(True, scenario=shared))
    assert len(set(explored[:3].tolist())) == 3      # its own exploration each
    # the exploration is the rollout's own key's, with or without a scenario
    mine = flown(env, policy, theta, sigma, h, own, params.nominal, T_max=T,
                 rng_block=block, trajectory=True)[1].eps
    theirs = flown(env, policy, theta, sigma, h, own, params, T_max=T, rng_block=block,
                   trajectory=True, scenario=shared)[1].eps
    np.testing.assert_array_equal(np.asarray(mine), np.asarray(theirs))


EM_CASES = {
    "power kl": ({"name": "power", "kl_bound": 1.0}, {"scenarios": 4}),
    "power kl + elite + reuse + cvar": ({"name": "power", "kl_bound": 1.0, "elite": 8,
                                         "reuse": 4, "cvar": 0.5}, {"scenarios": 4}),
    "mcem kl step + reuse": ({"name": "mcem", "kl_bound": 2.0, "reuse": 4, "T_max": T},
                             {"scenarios": 4}),
    "mcem cvar, no scenarios": ({"name": "mcem", "T_max": T, "kl_bound": 2.0, "cvar": 0.25},
                                {}),
    "reps fixed": ({"name": "reps"}, {"scenarios": 2, "fixed": True, "seed": 3}),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=[] if "elite" in n else
                                                [pytest.mark.slow]) for n in EM_CASES])
def test_tell_on_a_plans_scenarios_is_the_update(name):
    algo, randomize = EM_CASES[name]
    run = lqr_run({"H": T, **algo} if algo["name"] != "mcem" else algo, randomize)
    alg = run.method.make(run.env, run.policy, run.config)
    update, ask, tell = jax.jit(alg.update), jax.jit(alg.ask), jax.jit(alg.tell)
    state, hp = alg.init(jnp.array([-1.0, -1.0])), run.hparams
    K = scenarios.count(hp.env)
    for i in range(3):
        key = jax.random.fold_in(jax.random.key(5), i)
        want, want_m = update(state, key, hp)
        plan = ask(state, key, hp)
        if K:
            np.testing.assert_array_equal(np.asarray(plan.scenario), np.arange(M) % K)
            gains = np.asarray(plan.models.gain)
            for g in range(K):                       # one model per group
                assert np.all(gains[g::K] == gains[g])
            assert len(set(gains[:K].tolist())) == K
        got, got_m = tell(state, plan, fly(run, plan, hp, state), hp)
        np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta), rtol=1e-5,
                                   atol=1e-6)
        if "cvar" in algo:
            kept = math.ceil(algo["cvar"] * (K or M)) * (M // K if K else 1)
            assert int(want_m.extra["cvar_rollouts"]) == kept
        state = want
    assert not np.allclose(np.asarray(state.theta), [-1.0, -1.0])


@pytest.mark.parametrize("algo", [
    pytest.param({"name": "cem", "elite": 4}, marks=pytest.mark.slow),
    pytest.param({"name": "evosax:CMA_ES"}, marks=pytest.mark.slow),
    {"name": "cem", "elite": 4, "cvar": 0.25}])
def test_a_candidate_flies_every_scenario_and_is_judged_by_their_mean_or_cvar(algo):
    run = lqr_run({"H": T, **algo}, {"scenarios": 4})
    alg = run.method.make(run.env, run.policy, run.config)
    state, hp = alg.init(jnp.array([-1.0, -1.0])), run.hparams
    key = jax.random.key(3)
    plan = jax.jit(alg.ask)(state, key, hp)
    n = plan.horizons.shape[0]
    m = n // 4
    assert n == m * 4 and m == run.config.rollouts
    np.testing.assert_array_equal(np.asarray(plan.scenario), np.tile(np.arange(4), m))
    gains = np.asarray(plan.models.gain).reshape(m, 4)
    assert np.all(gains == gains[0])                 # every candidate on the same 4 models
    want, want_m = jax.jit(alg.update)(state, key, hp)
    got, _ = jax.jit(alg.tell)(state, plan, fly(run, plan, hp), hp)
    np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta), rtol=1e-5,
                               atol=1e-6)
    assert int(want_m.rollouts) == n
    # the fitness: per candidate the mean (or CVaR) over its scenarios' returns
    ret = np.asarray(jnp.sum(fly(run, plan, hp).rewards, (1, 2))).reshape(m, 4)
    eps = algo.get("cvar", 1.0)
    k = math.ceil(eps * 4)
    expect = np.sort(ret, 1)[:, :k].mean(1)
    np.testing.assert_allclose(np.asarray(scenarios.cvar(jnp.asarray(ret), eps)), expect,
                               rtol=1e-6)
    assert float(want_m.explore_return) == pytest.approx(expect.mean(), rel=1e-5)




@pytest.mark.parametrize("algo,change", [
    ({"name": "power", "H": T}, "scale"),                   # rewards as probabilities: a ratio
    pytest.param({"name": "power", "H": T, "kl_bound": 1.0}, "shift",   # the episode form
                 marks=pytest.mark.slow),
    pytest.param({"name": "mcem", "T_max": T, "kl_bound": 2.0}, "shift",  # the step form
                 marks=pytest.mark.slow),
])
def test_a_return_is_judged_within_its_model(algo, change):
    """Changing every reward of one scenario's rollouts alike (an easier model) moves nothing
    when returns are judged within their groups, and moves the update without scenarios."""
    for randomize, invariant in (({"scenarios": 4}, True), ({}, False)):
        run = lqr_run(algo, randomize)
        alg = run.method.make(run.env, run.policy, run.config)
        hp = run.hparams
        state = alg.init(jnp.array([-1.0, -1.0]))
        plan = jax.jit(alg.ask)(state, jax.random.key(9), hp)
        res = fly(run, plan, hp, state)
        # positive rewards (a probability form needs them): the cost shifted onto [0, 1]
        r = jnp.exp(res.rewards / 50.0)
        group = np.arange(M) % 4
        factor = jnp.asarray([1.0, 3.0, 0.5, 7.0])[group][:, None, None]
        bonus = jnp.asarray([0.0, 0.4, -0.3, 0.9])[group][:, None, None]
        other = r * factor if change == "scale" else r + bonus * res.mask[..., None]
        tell = jax.jit(alg.tell)
        a, b = (np.asarray(tell(state, plan, Results(x, res.mask), hp)[0].theta)
                for x in (r, other))
        if invariant:
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        else:
            assert not np.allclose(a, b, rtol=1e-3)


def test_the_cvar_keeps_the_worst_groups():
    from mcem_jax.methods.accel.scenarios import kept

    ret = jnp.asarray([[5.0], [1.0], [9.0], [2.0], [6.0], [0.5], [8.0], [3.0]])
    stats = type("S", (), {"ret": ret})()
    h = jnp.full((8,), 9, jnp.int32)
    group = scenarios.groups(8, 4)                 # means 5.5, 0.75, 8.5, 2.5
    usable = jnp.ones((8,), bool)
    keep = kept(stats, h, group, 4, usable, jnp.float32(0.5), "return")
    np.testing.assert_array_equal(np.asarray(keep), np.isin(np.arange(8) % 4, [1, 3]))
    # a group with a broken rollout is the worst, however well the others did
    broken = usable.at[2].set(False)
    keep = kept(stats, h, group, 4, broken, jnp.float32(0.25), "return")
    np.testing.assert_array_equal(np.asarray(keep), (np.arange(8) % 4 == 2) & np.asarray(broken))
    # without scenarios: the worst rollouts themselves (EPOpt's sorting)
    keep = kept(stats, h, group, 0, usable, jnp.float32(0.25), "return")
    np.testing.assert_array_equal(np.asarray(keep), np.isin(np.arange(8), [1, 5]))


def test_fixed_scenarios_are_the_same_every_iteration_and_follow_their_seed():
    def models_of(randomize, iterations=2):
        run = lqr_run({"name": "power", "H": T}, randomize)
        alg = run.method.make(run.env, run.policy, run.config)
        state = alg.init(jnp.array([-1.0, -1.0]))
        return [np.asarray(alg.ask(state, jax.random.key(i), run.hparams).models.gain)
                for i in range(iterations)]
    a, b = models_of({"scenarios": 4, "fixed": True})
    np.testing.assert_array_equal(a, b)
    c, d = models_of({"scenarios": 4})
    assert not np.array_equal(c, d)
    other = models_of({"scenarios": 4, "fixed": True, "seed": 1}, 1)[0]
    assert not np.array_equal(a, other)


@pytest.mark.parametrize("env_extra,algo,field", [
    ({"scenarios": 0}, {"name": "power"}, "env.randomize.scenarios"),
    ({"scenarios": -3}, {"name": "power"}, "env.randomize.scenarios"),
    ({"scenarios": 2.5}, {"name": "power"}, "env.randomize.scenarios"),
    ({"scenarios": 9}, {"name": "power"}, "env.randomize.scenarios"),     # > 16 // 2
    ({}, {"name": "power", "cvar": 0}, "algo.cvar"),
    ({}, {"name": "power", "cvar": 1.2}, "algo.cvar"),
    ({}, {"name": "power", "cvar": "half"}, "algo.cvar"),
    ({"fixed": True}, {"name": "power"}, "env.randomize.fixed"),
    ({"scenarios": 2, "seed": 4}, {"name": "power"}, "env.randomize.seed"),
    ({"scenarios": 9}, {"name": "reinforce"}, "env.randomize.scenarios"),  # > 16 // 2
    ({}, {"name": "cem", "cvar": 0.5}, "algo.cvar"),
])
def test_bad_scenarios_and_cvar_are_one_line_naming_the_key(env_extra, algo, field):
    with pytest.raises(ConfigError) as e:
        lqr_run(algo, env_extra)
    assert field in str(e.value) and "\n" not in str(e.value)


def test_scenarios_on_an_environment_flown_outside_jax_is_one_line(tmp_path):
    pytest.importorskip("gymnasium")
    from mcem_jax.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[env]\nname = "gymnasium:CartPole-v1"\nrandomize = { scenarios = 2 }\n'
                   '[algo]\nname = "power"\n')
    assert main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert not (tmp_path / "o").exists()


def test_a_sessions_plan_lists_the_scenarios_and_which_rollout_flies_which(tmp_path):
    from mcem_jax.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[env]\nname = "lqr"\nrandomize = { gain = { uniform = [0.2, 1.8] }, '
                   'scenarios = 4 }\n[policy]\nname = "linear"\n'
                   f'[algo]\nname = "power"\nrollouts = {M}\nkl_bound = 1.0\n')
    assert main(["ask", str(tmp_path / "s"), "--config", str(cfg)]) == 0
    plan = json.loads((tmp_path / "s" / "plan.json").read_text())
    assert plan["scenario"] == (np.arange(M) % 4).tolist()
    assert len(plan["scenarios"]) == 4
    for i, g in enumerate(plan["scenario"]):
        assert plan["models"]["gain"][i] == plan["scenarios"][g]["gain"]


def test_a_test_set_reports_the_cvar_over_its_models():
    from mcem_jax.experiments.testset import fly_controllers

    run = lqr_run({"name": "power"})
    gains = {"gain": np.linspace(0.2, 1.8, 8)}
    t = fly_controllers(run, {0: np.array([-1.0, -1.0]), 1: np.array([-2.0, -2.5])}, gains,
                        episodes=2, steps=T)
    s = t.summary()
    by_model = np.sort(t.score.mean(axis=(0, 2)))
    assert s["cvar25"] == pytest.approx(by_model[:2].mean())
    assert s["cvar10"] == pytest.approx(by_model[0]) == s["worst_model"]["mean"]
    assert s["cvar25"] > s["cvar10"]


@pytest.mark.slow
def test_on_the_robust_lqr_plant_scenarios_and_cvar_raise_the_held_out_worst_case():
    """configs/lqr_robust.toml (docs/robust_lqr_results.md), 3 seeds: PoWER trained on 8
    shared scenarios with a CVaR of 50% has a held-out worst case above both the nominal- and
    the per-rollout-trained PoWER by more than their spread; CMA-ES trained on the nominal gain
    blows up on a held-out gain (every seed), on 8 scenarios with a CVaR of 25% on none."""
    from pathlib import Path

    from mcem_jax.core.randomize import nominal, read_models
    from mcem_jax.experiments.testset import fly_controllers
    from mcem_jax.training.loop import train

    root = Path(__file__).resolve().parents[1]
    runs = {r.name: r for r in load_runs(root / "configs" / "lqr_robust.toml",
                                         ["train.seeds=3"])}
    gains = read_models(root / "configs" / "lqr_models" / "gains.toml", runs["power_nominal"].env,
                        nominal(runs["power_nominal"].hparams.env))

    def worst(name):
        run = runs[name]
        thetas = np.asarray(train(run, progress=False)["theta"])[:, -1]
        t = fly_controllers(run, dict(enumerate(thetas)), gains, episodes=10, seed=2024)
        return np.nan_to_num(t.score.mean(axis=2), nan=-np.inf).min(axis=1)    # per seed

    robust = worst("power_cvar50")
    for other in ("power_nominal", "power_per_rollout"):
        w = worst(other)
        assert robust.mean() - w.mean() > max(w.std(), robust.std(), 0.3), (other, robust, w)
    stiff, held = worst("cmaes_nominal"), worst("cmaes_cvar25")
    assert np.max(stiff) < 5 * np.min(held) < 0, (stiff, held)   # blown up against held


def test_a_method_that_does_not_share_scenarios_refuses_them_in_one_line(monkeypatch):
    """A user's method registered without ``scenarios`` (tests/user_problem/random_search.py)."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).parent / "user_problem"))
    with pytest.raises(ConfigError) as e:
        lqr_run({"name": "random_search:METHOD"}, {"scenarios": 2})
    assert "env.randomize.scenarios" in str(e.value) and "\n" not in str(e.value)
    assert "reinforce" in str(e.value)               # the methods that do, named


PG_CASES = {
    "reinforce": {"name": "reinforce", "lr": 0.01},
    "gpomdp + cvar": {"name": "gpomdp", "lr": 0.01, "cvar": 0.5},
    "enac": {"name": "enac", "lr": 0.3},
}


@pytest.mark.parametrize("name", list(PG_CASES))
def test_a_gradient_methods_groups_tell_is_the_update_and_judge_within_the_model(name):
    """REINFORCE, G(PO)MDP (with a CVaR) and eNAC on 4 shared scenarios: ``tell`` on the plan's
    rollouts is the update, and a bonus per group on every step (an easier model) changes
    nothing, while without scenarios the same bonus moves the step."""
    algo = {"H": T, "sigma": 0.5, **PG_CASES[name]}
    for randomize, invariant in (({"scenarios": 4}, True), ({}, False)):
        run = lqr_run(algo, randomize)
        alg = run.method.make(run.env, run.policy, run.config)
        hp, state = run.hparams, alg.init(jnp.array([-1.0, -1.0]))
        key = jax.random.key(3)
        plan = jax.jit(alg.ask)(state, key, hp)
        sigma = jnp.broadcast_to(jnp.asarray(hp.sigma, jnp.float32), state.theta.shape)
        _, traj = flown(run.env, run.policy, plan.theta, sigma, plan.horizons, plan.keys,
                        hp.env, T_max=T, trajectory=True,
                        **({} if plan.scenario_keys is None else
                           {"scenario": plan.scenario_keys}))
        tell = jax.jit(alg.tell)
        got, metrics = tell(state, plan, Results(traj.reward, traj.mask), hp)
        if invariant:
            np.testing.assert_array_equal(np.asarray(plan.scenario), np.arange(M) % 4)
            want, _ = jax.jit(alg.update)(state, key, hp)
            np.testing.assert_allclose(np.asarray(got.theta), np.asarray(want.theta),
                                       rtol=1e-5, atol=1e-6)
            if "cvar" in algo:                       # the worst 2 of 4 groups of 4
                assert int(metrics.extra["cvar_rollouts"]) == M // 2
        assert np.linalg.norm(np.asarray(got.theta) - np.asarray(state.theta)) > 0
        if "cvar" in algo:      # an easier model is not a worst one: the CVaR is meant to see it
            continue
        bonus = jnp.asarray([0.0, 40.0, -25.0, 90.0])[np.arange(M) % 4][:, None, None]
        other, _ = tell(state, plan, Results(traj.reward + bonus * traj.mask[..., None],
                                             traj.mask), hp)
        moved = np.asarray(other.theta) - np.asarray(state.theta)
        step = np.asarray(got.theta) - np.asarray(state.theta)
        if invariant:
            np.testing.assert_allclose(moved, step, rtol=2e-3, atol=1e-5)
        else:
            assert not np.allclose(moved, step, rtol=1e-2)


def test_reinforces_returns_within_a_group_are_relative_to_the_others_mean():
    """The estimate by its definition, in NumPy: ``R_i`` less the mean of the other rollouts of
    its group (leave-one-out), then REINFORCE's optimal baseline; a failed rollout left out."""
    from mcem_jax.methods.baselines.gradients import estimate

    rng = np.random.default_rng(4)
    m, H, d, K = 8, 5, 3, 2
    eps = rng.normal(size=(m, H, d))
    rewards = rng.normal(size=(m, H)) + 6.0 * (np.arange(m) % K)[:, None]   # group 1 easier
    good = np.ones(m, bool)
    good[5] = False
    sigma = np.array([0.5, 1.0, 2.0])
    group = np.arange(m) % K
    got, _ = jax.jit(estimate, static_argnums=(0, 6, 8))(
        "reinforce", jnp.asarray(eps, jnp.float32), jnp.ones((m, H)),
        jnp.asarray(rewards, jnp.float32), jnp.asarray(good), jnp.asarray(sigma, jnp.float32),
        False, jnp.asarray(group), K)
    psi = (eps / sigma ** 2).sum(1)
    R = rewards.sum(1)
    rel = np.array([R[i] - np.mean([R[j] for j in range(m) if group[j] == group[i]
                                    and j != i and good[j]]) for i in range(m)])
    w = good / good.sum()
    b = (w[:, None] * psi ** 2 * rel[:, None]).sum(0) / (w[:, None] * psi ** 2).sum(0)
    want = (w[:, None] * psi * (rel[:, None] - b)).sum(0)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)
