"""The opt-in counter-hash generator (train.prng = "hash"): its draws look right, its keys
split and fold apart, and learning with it matches threefry statistically."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax import prng
from mcem_jax.config import ConfigError, load_runs
from mcem_jax.train import train


def test_hash_draws_have_the_right_moments_and_uniform_bits():
    n = 1_000_000
    z = np.asarray(jax.random.normal(prng.key(1, "hash"), (n,)), np.float64)
    for value, expect, se in [(z.mean(), 0.0, 1 / np.sqrt(n)), (z.var(), 1.0, np.sqrt(2 / n)),
                              ((z ** 3).mean(), 0.0, np.sqrt(15 / n)),
                              ((z ** 4).mean(), 3.0, np.sqrt(96 / n))]:
        assert abs(value - expect) < 5 * se, (value, expect, se)
    top = np.asarray(jax.random.bits(prng.key(2, "hash"), (n,))) >> 24     # the top byte
    counts = np.bincount(top, minlength=256)
    chi2 = ((counts - n / 256) ** 2 / (n / 256)).sum()
    assert chi2 < 255 + 5 * np.sqrt(2 * 255)                                # 255 dof


def test_hash_keys_split_and_fold_apart_and_are_deterministic():
    k = prng.key(0, "hash")
    a, b = jax.random.split(k)
    draws = [np.asarray(jax.random.normal(x, (8,))) for x in (k, a, b, jax.random.fold_in(k, 1),
                                                              jax.random.fold_in(k, 2))]
    for i in range(len(draws)):
        for j in range(i):
            assert not np.allclose(draws[i], draws[j])
    np.testing.assert_array_equal(np.asarray(jax.random.normal(prng.key(0, "hash"), (8,))),
                                  draws[0])
    # neighbouring seeds' streams are uncorrelated
    x = np.asarray(jax.random.normal(prng.key(10, "hash"), (100_000,)))
    y = np.asarray(jax.random.normal(prng.key(11, "hash"), (100_000,)))
    assert abs(np.corrcoef(x, y)[0, 1]) < 5 / np.sqrt(len(x))


@pytest.mark.slow
def test_learning_with_the_hash_matches_threefry_statistically():
    finals = {}
    for name in prng.PRNGS:
        run = load_runs("configs/synthetic.toml", [f'train.prng="{name}"', "train.iterations=20"])[0]
        finals[name] = train(run, progress=False)["eval_return"][:, -1]
    a, b = finals["threefry"], finals["hash"]
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    assert abs(a.mean() - b.mean()) < 4 * se, (a.mean(), b.mean(), se)
    assert not np.allclose(a, b)                         # really another stream
    with pytest.raises(ConfigError, match="train.prng must be one of"):
        load_runs("configs/synthetic.toml", ['train.prng="xorshift"'])
