"""Rollouts flown in chunks (``algo.chunk``, :func:`mcem_jax.core.rollout.auto_chunk`): the same
numbers as one batch, the chunks a sequential loop, and the engine's rule."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import em_stats

from mcem_jax.core.horizons import geometric_weights, sample_horizons
from mcem_jax.core.rollout import CHUNK_VALUES, auto_chunk, exploration, rollouts
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.experiments.registry import get_env, get_policy

SYN = get_env("synthetic")
POLICY = get_policy(SYN)


def _flown(chunk, m=20, axis="first", **kw):
    horizons = sample_horizons(jax.random.key(3), m, 0.95, 60, "renormalise")
    keys = jax.random.split(jax.random.key(5), m)
    b0, rho = geometric_weights(0.9, 0.99)
    f = lambda h, k: rollouts(SYN, POLICY, jnp.array([-6.0, 2.0]), jnp.ones(2), h, k,
                              SYN.make_params(noise=0.01), em_stats(SYN, POLICY, b0, rho),
                              T_max=60, rollout_axis=axis, chunk=chunk, **kw)
    return jax.jit(f), (horizons, keys)


@pytest.mark.parametrize("chunk, axis, kw", [
    (8, "first", {}),                                  # 3 chunks of 7 and one padded rollout
    (5, "last", {"rng_block": 16}),                    # 4 chunks of 5, no padding
    (7, "first", {"trajectory": True, "rng_block": 0}),
])
def test_chunks_give_one_batchs_numbers(chunk, axis, kw):
    whole, args = _flown(0, axis=axis, **kw)
    chunked, _ = _flown(chunk, axis=axis, **kw)
    a, b = whole(*args), chunked(*args)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.shape == y.shape
        np.testing.assert_allclose(np.asarray(y, float), np.asarray(x, float), rtol=1e-6,
                                   atol=1e-7)


def test_a_plans_exploration_is_chunked_with_its_rollouts():
    m, T = 20, 60
    horizons = jnp.full((m,), T - 1, jnp.int32)
    keys = jax.random.split(jax.random.key(5), m)
    eps = exploration(keys, 0.5 * jnp.ones(2), T_max=T)          # (m, T, d), per rollout
    b0, rho = geometric_weights(0.9, 0.99)
    fly = lambda chunk: jax.jit(lambda e: rollouts(
        SYN, POLICY, jnp.zeros(2), jnp.zeros(2), horizons, keys, SYN.make_params(),
        em_stats(SYN, POLICY, b0, rho), T_max=T, eps=e, chunk=chunk)[0])(eps)
    a, b = fly(0), fly(6)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(y, float), np.asarray(x, float), rtol=1e-6)


def test_the_chunks_are_a_loop_over_batches_of_the_chunk():
    """20 rollouts in chunks of at most 8: one loop of 3 over batches of 7 (one padded); one
    batch has no such loop (its loop over steps is a ``while``)."""
    chunked, args = _flown(8)
    whole, _ = _flown(0)
    text = str(jax.make_jaxpr(chunked)(*args))
    assert re.findall(r"length=(\d+)", text).count("3") == 1
    assert "i32[3,7]" in text                                  # the horizons, in 3 batches of 7
    assert "length=3" not in str(jax.make_jaxpr(whole)(*args))


def test_the_engines_rule():
    """Chunks of 2^19 / d rollouts (at least 8) on a CPU when the batch is larger; never on
    an accelerator, never at the thesis's sizes."""
    assert auto_chunk(1024, 10001, "cpu") == CHUNK_VALUES // 10001 == 52
    assert auto_chunk(4096, 1001, "cpu") == 523
    assert auto_chunk(523, 1001, "cpu") == 0                    # one chunk is the batch
    assert auto_chunk(64, 10 ** 6, "cpu") == 8                  # at least 8
    assert auto_chunk(4096, 12, "cpu") == 0
    assert auto_chunk(1 << 20, 10001, "gpu") == 0
    assert auto_chunk(1024, 10001) == (52 if jax.default_backend() == "cpu" else 0)


@pytest.mark.slow
def test_no_built_in_config_is_chunked():
    """Every config in configs/ flies its batch as one: the reproductions' numbers do not
    move."""
    checked = 0
    for path in sorted(Path("configs").glob("*.toml")):
        for run in load_runs(str(path)):
            m = getattr(run.config, "rollouts", None)
            if m is not None and getattr(run.config, "chunk", 0) is None:
                assert auto_chunk(m, run.policy.n_params, "cpu") == 0, (path, run.variant)
                checked += 1
    assert checked >= 10


def test_algo_chunk_reaches_the_update_with_the_same_numbers():
    """An ``mlp`` policy of 41 parameters, 24 rollouts: one batch against chunks of 10."""
    out = []
    for chunk in (0, 10):
        run = load_runs({"env": {"name": "synthetic"}, "policy": {"name": "mlp", "hidden": [10]},
                         "algo": {"name": "mcem", "rollouts": 24, "sigma": 0.05,
                                  "chunk": chunk}})[0]
        assert run.config.chunk == chunk
        alg = run.method.make(run.env, run.policy, run.config)
        state = alg.init(jnp.asarray(run.theta0, jnp.float32))
        out.append(jax.jit(alg.update)(state, jax.random.key(7),
                                       jax.tree.map(jnp.asarray, run.hparams)))
    for x, y in zip(jax.tree.leaves(out[0]), jax.tree.leaves(out[1])):
        np.testing.assert_allclose(np.asarray(y, float), np.asarray(x, float), rtol=1e-5,
                                   atol=1e-7)


def test_a_negative_chunk_names_the_field():
    with pytest.raises(ConfigError, match="algo.chunk"):
        load_runs({"env": {"name": "synthetic"}, "algo": {"name": "power", "chunk": -3}})
