"""The same sweep on 1 device, on 4 CPU devices, on 2 processes (jax.distributed), in pieces;
and the persistent compilation cache."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcem_jax.cli import main
from mcem_jax.experiments.config import ConfigError
from mcem_jax.experiments.store import Store

TINY = """
[env]
name = "synthetic"
[algo]
rollouts = 8
T_max = 20
elite = 2
reuse = 3
line_search = "sequential"
ls_rollouts = 2
ls_max = 3
[train]
iterations = 4
seeds = 2
eval_steps = 20
[sweep.grid]
"algo.gamma" = [0.85, 0.9, 0.95]
"""


def cli(args, env=None, **kw):
    return subprocess.Popen([sys.executable, "-m", "mcem_jax.cli", *args], env={**os.environ,
                            **(env or {})}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


def results(out):
    with Store(out / "sweep.sqlite") as s:
        return {r["key"]: r["result"] for r in s.rows()}


def assert_same(a, b):
    assert len(a) == 3 and set(a) == set(b)
    for k in a:
        for name in ("theta", "eval_return", "explore_return", "rollouts", "env_steps"):
            np.testing.assert_allclose(a[k][name], b[k][name], rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The sweep in this process, one device (3 points x 2 seeds; the [sweep] table's axis)."""
    tmp = tmp_path_factory.mktemp("devices")
    (tmp / "tiny.toml").write_text(TINY)
    assert main(["sweep", str(tmp / "tiny.toml"), "--out", str(tmp / "one"), "--quiet"]) == 0
    return tmp, results(tmp / "one")


@pytest.mark.slow
def test_four_cpu_devices_give_the_same_sweep(reference):
    tmp, ref = reference
    # 6 (point, seed) members over 4 devices: padded to 8, the padding dropped
    p = cli(["sweep", str(tmp / "tiny.toml"), "--out", str(tmp / "four"), "--quiet"],
            env={"JAX_NUM_CPU_DEVICES": "4"})
    text = p.communicate(timeout=300)[0]
    assert p.returncode == 0, text
    assert "on 4 device(s)" in text
    assert_same(ref, results(tmp / "four"))


@pytest.mark.slow
def test_two_processes_with_jax_distributed_give_the_same_sweep(reference):
    tmp, ref = reference
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    procs = [cli(["sweep", str(tmp / "tiny.toml"), "--out", str(tmp / f"proc{i}"), "--quiet",
                  "--coordinator", f"localhost:{port}", "--num-processes", "2",
                  "--process-id", str(i)], env={"JAX_NUM_CPU_DEVICES": "2"}) for i in range(2)]
    texts = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), texts
    assert "on 4 device(s)" in texts[0]                 # 2 processes x 2 devices, one mesh
    assert not (tmp / "proc1" / "sweep.sqlite").exists()  # only process 0 writes
    assert_same(ref, results(tmp / "proc0"))


def test_multi_process_flags_are_checked_before_anything_starts(tmp_path, capsys):
    tmp = tmp_path
    (tmp / "tiny.toml").write_text(TINY)          # no sweep needed: the flags fail first
    for flags, msg in [(["--coordinator", "localhost:1"], "needs --num-processes"),
                       (["--coordinator", "localhost:1", "--num-processes", "2",
                         "--process-id", "2"], "--process-id must be in 0..1"),
                       (["--devices", "0"], "--devices 0")]:
        assert main(["sweep", str(tmp / "tiny.toml"), "--out", str(tmp / "bad"), *flags]) == 2
        assert msg in capsys.readouterr().err


@pytest.mark.slow
def test_a_sweep_in_pieces_equals_it_whole(reference, capsys):
    tmp, ref = reference
    assert main(["sweep", str(tmp / "tiny.toml"), "--out", str(tmp / "pieces"), "--quiet",
                 "--chunk", "2"]) == 0
    assert "3 to run in 2 piece(s)" in capsys.readouterr().out
    assert_same(ref, results(tmp / "pieces"))
    for bad in ("0", "two", "1.5"):
        with pytest.raises(ConfigError, match="--chunk must be 'auto' or a positive number"):
            from mcem_jax.experiments.sweep import chunk_size
            chunk_size(bad, None, 3)


@pytest.mark.slow
def test_the_compilation_cache_is_filled_once_and_then_read(tmp_path):
    from mcem_jax.training.cache import cache_dir

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    cache = tmp_path / "cache"
    env = {"MCEM_JAX_CACHE_DIR": str(cache)}
    first = cli(["run", str(cfg), "--out", str(tmp_path / "a"), "--quiet"], env=env)
    assert first.wait(timeout=300) == 0
    entries = sorted(p.name for p in cache.iterdir())
    assert any(name.startswith("jit_steps") for name in entries), entries   # the update
    kept = sorted(p.name for p in (cache / "programs").iterdir())
    # its program, for the next run: the key, and the executable it names
    assert sorted(Path(p).suffix for p in kept) == [".executable", ".program"], kept
    second = cli(["run", str(cfg), "--out", str(tmp_path / "b"), "--quiet"], env=env)
    assert second.wait(timeout=300) == 0
    assert sorted(p.name for p in cache.iterdir()) == entries   # every program was a cache hit
    assert sorted(p.name for p in (cache / "programs").iterdir()) == kept
    assert (tmp_path / "a" / "metrics.csv").read_text() == (tmp_path / "b" / "metrics.csv").read_text()
    os.environ["MCEM_JAX_CACHE_DIR"], old = "off", os.environ["MCEM_JAX_CACHE_DIR"]
    try:
        assert cache_dir() is None
    finally:
        os.environ["MCEM_JAX_CACHE_DIR"] = old


SHARDED_UPDATE = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mcem_jax import EMConfig, EMHParams, get_env, get_policy, make_em
env = get_env("synthetic"); policy = get_policy(env)
sh = NamedSharding(Mesh(np.array(jax.devices()), ("rollouts",)), PartitionSpec("rollouts"))
hp = EMHParams(0.95, 0.99, jnp.ones(2), env.make_params(noise=0.01))
out = []
for sharding, axis in ((None, "first"), (sh, "first"), (sh, "last")):
    cfg = EMConfig(rollouts=16, T_max=30, elite=3, reuse=4, rng_block=10, rollout_axis=axis)
    alg = make_em(env, policy, cfg, rollout_sharding=sharding)
    state = alg.init(jnp.array([-10.0, 3.0]))
    for i in range(3):
        state, metrics = jax.jit(alg.update)(state, jax.random.key(i), hp)
    out.append(np.asarray(state.theta))
assert jax.device_count() == 4
assert not np.allclose(out[0], [-10.0, 3.0])
for o in out[1:]:
    np.testing.assert_allclose(out[0], o, rtol=1e-5)
print("OK", out[1:])
"""


@pytest.mark.slow
def test_one_update_sharded_over_four_devices_equals_it_unsharded():
    p = subprocess.run([sys.executable, "-c", SHARDED_UPDATE], capture_output=True, text=True,
                       env={**os.environ, "JAX_NUM_CPU_DEVICES": "4"}, timeout=300)
    assert p.returncode == 0 and "OK" in p.stdout, p.stdout + p.stderr
