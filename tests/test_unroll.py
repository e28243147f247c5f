"""``Env.unroll``: several steps an iteration of the rollout loop are speed only. The
synthetic problem declares 2, which gives its numbers bit for bit on every kind of rollout it
flies (tested here); 3, with a remainder of a block, may round a trajectory's last bit
differently (XLA fuses other operations together). The kernel counter
(``scripts/hlo_kernels.py``) sees the fewer kernels a step it buys."""

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import em_stats

from mcem_jax.core import prng
from mcem_jax.core.rollout import evaluate, rollouts, steps_per_iteration
from mcem_jax.envs import Env
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.methods.em import make_em

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import hlo_kernels  # noqa: E402

M, T = 6, 40


def unrolled(name: str, k: int) -> Env:
    """``name``'s environment with ``k`` steps an iteration in every batch."""
    return dataclasses.replace(get_env(name), unroll=k, unroll_from=1)


def assert_identical(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and la
    for x, y in zip(la, lb):
        assert x.shape == y.shape and x.dtype == y.dtype
        assert np.array_equal(np.asarray(x), np.asarray(y))


THETA = [-8.8, 2.8]         # near the optimum at noise 0.003 (docs/optimum.md): rewards earned


def flown(env, block, axis, **static):
    policy = get_policy(env)
    theta = jnp.asarray(THETA, jnp.float32)
    keys = jax.random.split(jax.random.key(5), M)
    horizons = jnp.array([0, 3, 17, 25, 39, 39], jnp.int32)
    red = em_stats(env, policy, jnp.float32(1.0), jnp.float32(0.97))
    return jax.jit(lambda h, k: rollouts(env, policy, theta, 0.3 * jnp.ones(2), h, k,
                                         env.default_params(), red, T_max=T, rng_block=block,
                                         rollout_axis=axis, **static))(horizons, keys)


def test_the_synthetic_problem_declares_two_steps_an_iteration_from_1024_rollouts():
    syn = get_env("synthetic")
    assert (syn.unroll, syn.unroll_from) == (2, 1024)
    assert [steps_per_iteration(syn, m) for m in (1, 50, 1023, 1024, 4096)] == [1, 1, 1, 2, 2]
    assert steps_per_iteration(get_env("robba"), 4096) == 1   # no faster (docs/formulations.md)
    # below 1024 the program is the one of one step an iteration
    plain = dataclasses.replace(syn, unroll=1)
    assert hlo_kernels.kernels_per_step(program_text(syn)) == hlo_kernels.kernels_per_step(
        program_text(plain))


@pytest.mark.parametrize("block", [0, 16, 50])
@pytest.mark.parametrize("axis", ["first", "last"])
def test_two_steps_an_iteration_give_the_rollouts_bit_for_bit(block, axis):
    """Blocks of per-step or blocked draws (50 is more than T_max), both layouts, stopping
    early or run to the end with a trajectory."""
    for static in (dict(), dict(trajectory=True)):
        assert_identical(flown(unrolled("synthetic", 2), block, axis, **static),
                         flown(unrolled("synthetic", 1), block, axis, **static))


def test_three_steps_an_iteration_give_the_rollouts_to_float_rounding():
    """Blocks of 16 steps: five iterations of 3 and a remainder of 1."""
    a = flown(unrolled("synthetic", 3), 16, "first", trajectory=True)
    b = flown(unrolled("synthetic", 1), 16, "first", trajectory=True)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), rtol=1e-5,
                                   atol=1e-5)


def test_the_update_and_the_evaluation_are_unchanged_by_unroll():
    run = load_runs("configs/synthetic.toml", ["algo.rollouts=24"])[0]
    hp = jax.tree.map(jnp.asarray, run.hparams)
    out = {}
    for k in (1, 2):
        env = dataclasses.replace(run.env, unroll=k, unroll_from=1)
        alg = make_em(env, run.policy, run.config)
        state = alg.init(jnp.asarray(THETA, jnp.float32))
        upd = jax.jit(alg.update)(state, prng.key(1, run.prng), hp)
        ev = jax.jit(lambda th: evaluate(env, run.policy, th, prng.key(2, run.prng), hp.env,
                                         n=5, T=100))(state.theta)
        out[k] = (upd, ev)
    assert float(out[1][1][0]) > 0               # a controller that earns reward: numbers move
    assert_identical(out[2], out[1])


def test_unroll_must_be_a_positive_integer():
    env = get_env("synthetic")
    for field in ("unroll", "unroll_from"):
        for bad in (0, -1, 1.5, True):
            with pytest.raises(ValueError, match=field):
                dataclasses.replace(env, **{field: bad})


def program_text(env):
    run = load_runs("configs/synthetic.toml", ["algo.rollouts=32"])[0]
    alg = make_em(env, run.policy, run.config)
    state = alg.init(jnp.zeros(2, jnp.float32))
    hp = jax.tree.map(jnp.asarray, run.hparams)
    return jax.jit(alg.update).lower(state, prng.key(0, run.prng), hp).compile().as_text()


def test_the_kernel_counter_reads_the_update_loop():
    one, two = program_text(unrolled("synthetic", 1)), program_text(unrolled("synthetic", 2))
    loops1, loops2 = hlo_kernels.loops(one), hlo_kernels.loops(two)
    # one rollout loop at the top (blocks, stopping early: no trip count), its steps inside
    assert [lp.depth for lp in loops1] == [0, 1] and loops1[0].trip_count is None
    assert loops1[1].trip_count == 50 and loops2[1].trip_count == 25
    per1 = hlo_kernels.kernels_per_step(one, 1)
    assert per1 == pytest.approx(hlo_kernels.per_iteration(one, loops1[0]) / 50)
    assert per1 > loops1[1].kernels > 0          # the block's draws add to the steps' kernels
    assert hlo_kernels.kernels_per_step(two, 2) < per1       # fused across two steps


def test_the_kernel_counter_counts_nested_iterations():
    def f(x):
        def inner(i, y):
            return jnp.sin(y) * jnp.float32(1.0001) + jnp.sum(y) * jnp.float32(1e-3)
        return jax.lax.fori_loop(0, 300, lambda i, y: jax.lax.fori_loop(0, 70, inner, y) + 1.0,
                                 x)
    text = jax.jit(f).lower(jnp.ones(8, jnp.float32)).compile().as_text()
    found = hlo_kernels.loops(text)
    assert [(lp.depth, lp.trip_count) for lp in found] == [(0, 300), (1, 70)]
    outer, inner = found
    comps, _ = hlo_kernels.computations(text)
    cond = sum(op not in hlo_kernels.FREE for op, _ in comps[inner.condition])
    assert cond >= 1 and inner.kernels > cond           # the compare; the body's work
    # an outer iteration: its own kernels, the inner body and condition 70 times, the condition
    # once more
    assert hlo_kernels.per_iteration(text, outer) == outer.kernels + 70 * inner.kernels + cond
    assert hlo_kernels.kernels_per_step(text) == pytest.approx(
        hlo_kernels.per_iteration(text, outer) / 70)
    assert hlo_kernels.entry_kernels(text) > 0
    with pytest.raises(ValueError, match="ENTRY"):
        hlo_kernels.computations("HloModule nothing\n")


def test_the_formulations_page_is_its_record_and_says_what_became_of_each():
    import json

    import bench_formulations as bf
    docs = Path(__file__).resolve().parents[1] / "docs"
    rec = json.loads((docs / "formulations.json").read_text())
    assert (docs / "formulations.md").read_text() == bf.page(rec) + "\n"
    measured = {r["label"] for p in rec["programs"] for r in p["rows"]}
    for f in bf.FORMULATIONS:
        assert f.label in measured, f.label              # every formulation was measured
        assert f.engine or f.verdict                     # and says what became of it
    # the engine's row of every program: its own numbers, so "same" by construction
    assert all(p["rows"][0]["engine"] and p["rows"][0]["same_numbers"] for p in rec["programs"])


def test_the_packed_carry_formulation_flies_the_same_rollouts():
    import bench_formulations as bf
    with bf.packed_carry():
        packed = flown(unrolled("synthetic", 2), 16, "first", trajectory=True)
    assert_identical(packed, flown(unrolled("synthetic", 2), 16, "first", trajectory=True))
