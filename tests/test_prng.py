"""The opt-in counter-hash generator (train.prng = "hash"): its draws look right, its keys
split and fold apart, and learning with it matches threefry statistically."""

import jax
import numpy as np
import pytest

from mcem_jax.core import prng
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.training.loop import train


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


@pytest.mark.slow        # subprocesses, as the other script tests
def test_the_battery_page_counts_its_tests_and_adds_the_retests(tmp_path):
    """scripts/prng_stream.py --report: one row per dieharder line, the assessments counted,
    each --retest file's last line appended; a retest file without a result is refused."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    head = "        test_name   |ntup| tsamples |psamples|  p-value |Assessment\n"
    raw = tmp_path / "raw.txt"
    raw.write_text(head + "   diehard_birthdays|   0|       100|     100|0.52017885|  PASSED  \n"
                   "    rgb_permutations|   5|    100000|     100|0.99740564|   WEAK   \n"
                   "        dab_monobit2|  12|  65000000|       1|0.81838981|  PASSED  \n")
    again = tmp_path / "again.txt"
    again.write_text(head + "    rgb_permutations|   5|    100000|     100|0.99600000|   WEAK   \n"
                     "    rgb_permutations|   5|    100000|     200|0.61000000|  PASSED  \n")
    page = tmp_path / "page.md"
    cmd = [sys.executable, str(root / "scripts" / "prng_stream.py"), "--report", str(raw),
           "--page", str(page)]
    subprocess.run(cmd + ["--retest", str(again)], check=True, capture_output=True, cwd=root)
    text = page.read_text()
    assert "Tests run: 3; PASSED 2, WEAK 1, FAILED 0. The battery ran to its last test" in text
    retests = text.split("## The WEAK tests again")[1]
    assert "| rgb_permutations | 5 | 100000 | 200 | 0.61000000 | PASSED |" in retests
    assert "0.99600000" not in retests            # only a rerun's verdict, its last line
    empty = tmp_path / "empty.txt"
    empty.write_text("# dieharder was killed before its first result\n")
    bad = subprocess.run(cmd + ["--retest", str(empty)], capture_output=True, text=True, cwd=root)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "empty.txt" in bad.stderr
