"""Throughput, memory and latency of the engine, against NumPy, plain Python and the C reference.

    python scripts/bench.py [--repeats 7] [--processes 3] [--quick] [--only NAME ...]
                            [--out docs/bench_results]

Every figure is the median of ``--repeats`` timed calls after a warm-up call, each call ended by
``block_until_ready``; compilation (``jit(...).lower(...).compile()``) is timed separately. All
implementations run side by side in this one process (the C program as a subprocess between
them), so their ratios are measured under the same load. Sections (``--only``):

``targets``    the project's speed targets: the default update and the old default at m = 4096,
               the C program on all cores and NumPy, and at m = 64 the default update and the
               C program on one thread, back to back in 7 rounds (median and range of the
               ratios), beside a hand-fused JAX program of the C program's work
               (``floor_update``): what XLA:CPU does with this problem without the engine's
               generality.
``evosax``     one generation of evosax's SimpleES (CEM's settings, a 100-step rollout per
               candidate), the project's CEM and the default MCEM update, at m = 50 and 4096.
``steady``     ``mcem-jax run configs/synthetic.toml`` and ``mcem-jax sweep
               configs/noise_study.toml`` after their first iteration: environment steps per
               second (exploring, evaluation, line search) against the C reference's.
``synthetic``  one MCEM update on the synthetic problem at m in {64, ..., 16384}, T_max = 100,
               against (a) NumPy vectorised over rollouts, (b) a plain Python loop over rollouts
               and steps (small m only) and (c) ``scripts/reference/synthetic_limit.c`` compiled
               with ``-O3 -march=native -fopenmp`` on all cores. All do m x 100 steps of per-step
               exploration with a streaming E-step (the C program's work; MCEM also samples
               horizons and discounts, a few more flops per step). The engine runs with its
               defaults and with the old ones (threefry, per-step draws, rollouts first).
``sharded``    one update's rollouts sharded over one CPU device per core
               (``make_em(..., rollout_sharding=...)`` in a subprocess with
               ``JAX_NUM_CPU_DEVICES`` = cores), the default and the old default, beside C.
``layout``     ``algo.rollout_axis`` "first" against "last", side by side: the synthetic
               problem at m = 256 ... 16384 and the helicopter at m = 256, 1024 (the evidence
               for ``Env.rollouts_last``).
``profile``    where the synthetic update's time goes: the random numbers it draws, alone; the
               rollouts without the M-step; the whole update.
``helicopter`` one MCEM update of the helicopter (T_max = 600, per-step exploration), against
               the same work in NumPy and, at m = 64, in a Python loop
               (``scripts/reference/numpy_helicopter.py``).
``robba``      one MCEM update (with reuse) of RobBa, analytic and MJX, T_max = 200; the
               analytic model's work in NumPy and, at m = 64, in a Python loop
               (``scripts/reference/numpy_robba.py``).
``memory``     XLA's peak memory (arguments + outputs + temporaries, ``memory_analysis()``) of
               one update as T_max grows from 100 to 10,000 at m = 1024.
``latency``    ``mcem-jax run configs/synthetic.toml`` in a fresh process with a cold and with a
               warm compilation cache: wall time and the first iteration (compile) it reports.
``devices``    the same iteration with its seeds sharded over 1 and over 2 CPU devices (a
               subprocess per count): whether both cores help.
``early``      an update that stops once its batch has ended against the same update run for
               all ``T_max`` steps.
``compile``    the first iteration of every config in ``configs/`` and of every method, cold
               (empty compilation cache) and warm, each in a fresh process (``--match TEXT``:
               only the rows whose label contains it, remeasured and stamped, the rest kept).
``weighting``  the KL-bounded weighting's cost: the update at m = 4096 with and without
               ``algo.kl_bound`` (PoWER's episode form, MCEM's step form, REPS), alternating.
``scenarios``  shared scenarios' cost per environment step against a model per rollout:
               PoWER and CMA-ES on the helicopter's winds, PoWER on the LQR, MCEM on the
               synthetic problem, alternating.
``coldpath``   where the default run's cold first iteration goes (trace, lower, XLA compile),
               and the same programs compiled by XLA's classic emitters: compile time,
               iteration time, same numbers or not (the default run, m = 4096, RobBa, the
               helicopter).

``gym_workers``, ``flights``, ``flights_training``
               rollouts flown outside JAX on each flights backend (gymnasium's sync and async
               vectors, worker processes, EnvPool, Ray), and a training on each.
``flight_costs`` a HalfCheetah step flown outside JAX split into the policy's call and the
               simulator's step, for a linear policy, ARS's MLP and a bang-bang gait.
Writes ``OUT.json`` (every measurement) and ``OUT.md`` (the tables, with machine, versions, date
and command); docs/benchmarks.md quotes them.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import os
import platform
import random
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core import prng
from mcem_jax.core.rollout import auto_chunk
from mcem_jax.experiments.config import load_runs
from mcem_jax.methods.em import make_em
from mcem_jax.training.files import atomic

sys.path.insert(0, str(Path(__file__).resolve().parent / "reference"))
import numpy_helicopter  # noqa: E402
import numpy_robba  # noqa: E402
from provenance import git_commit, machine

ROOT = Path(__file__).resolve().parents[1]
C_SOURCE = ROOT / "scripts" / "reference" / "synthetic_limit.c"
SIZES = [64, 256, 1024, 4096, 16384]
PY_SIZES = [64, 256]
HELI_PY_SIZES = [64]     # the helicopter's Python loop takes about 1 s per rollout
ROBBA_PY_SIZES = [64]
T = 100
# the C reference's constants: theta, per-step exploration std, dynamics noise
THETA0, SIG, NOISE = (-1.0, -1.0), 0.1, 0.003
BLOCK = 50          # the engine's block (mcem_jax.core.rollout.BLOCK), for the explicit rows
OLD = dict(rng_block=0, rollout_axis="first", gen="threefry")   # the defaults before 2026-12-16
OLD_LABEL = '`train.prng="threefry"`, `algo.rng_block=0`, `algo.rollout_axis="first"` (the old default)'


def old_update(m: int, **kw):
    """The update with the settings that were the default until 2026-12-16 (threefry, per-step
    draws, rollouts first). ``(fn, args)``."""
    fn, fargs, _ = synthetic_update(m, **OLD, **kw)
    return fn, fargs


def median_time(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), times


def jax_timing(fn, args, repeats: int):
    """``(compile_s, median_s, times)`` of ``jit(fn)(*args)``, compile excluded from the calls."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    run = lambda: jax.block_until_ready(compiled(*args))
    try:
        run()                                               # warm-up
    except TypeError:
        # programs that close over large constants (the MJX model) cannot be called ahead of
        # time with their arguments alone: time the jitted function's first call instead
        jitted = jax.jit(fn)
        t = time.perf_counter()
        jax.block_until_ready(jitted(*args))
        compile_s = time.perf_counter() - t                 # compilation plus one call
        compiled = jitted
        run = lambda: jax.block_until_ready(compiled(*args))
    med, times = median_time(run, repeats)
    return compile_s, med, times, compiled


def synthetic_update(m: int, T_max: int = T, algo: str = "mcem", rng_block: int | None = None,
                     rollout_sharding=None, rollout_axis: str | None = None,
                     gen: str | None = None, extra: tuple[str, ...] = ()):
    """The engine's compiled update and its arguments, at the C reference's settings; the
    random numbers, block and layout are the defaults unless given."""
    sets = [f"algo.name=\"{algo}\"", f"algo.rollouts={m}", f"algo.T_max={T_max}",
            f"algo.H={T_max}", f"algo.sigma={SIG}", f"env.noise={NOISE}",
            f"policy.theta0={list(THETA0)}"]
    if rng_block is not None:
        sets.append(f"algo.rng_block={rng_block}")
    if rollout_axis is not None:
        sets.append(f"algo.rollout_axis=\"{rollout_axis}\"")
    if gen is not None:
        sets.append(f"train.prng=\"{gen}\"")
    run = load_runs(ROOT / "configs" / "synthetic.toml", sets + list(extra))[0]
    alg = make_em(run.env, run.policy, run.config, rollout_sharding=rollout_sharding)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    hp = jax.tree.map(jnp.asarray, run.hparams)
    return (lambda s, k, h: alg.update(s, k, h)), (state, prng.key(0, run.prng), hp), run


# --- what a user writes without JAX ------------------------------------------------------------

def numpy_iteration(theta, M, T, rng):
    """One iteration vectorised over rollouts (float64, NumPy's default): the C program's work."""
    x0 = 1.0 + 0.01 * rng.standard_normal(M)
    x1 = np.zeros(M)
    E = np.zeros((M, 2))
    num, den = np.zeros(2), 0.0
    for t in range(T):
        e = SIG * rng.standard_normal((M, 2))
        k = NOISE * rng.standard_normal((M, 2))
        E += e
        u = 1.0 / (1.0 + np.exp(-((theta[0] + e[:, 0]) * x0 + (theta[1] + e[:, 1]) * x1))) - 0.5
        x1 = x1 - u + k[:, 0]
        x0 = x0 - 0.1 * x1 + k[:, 1]
        rew = np.exp(-0.5 * (x0 * x0 + x1 * x1) / 0.03 ** 2)
        num += rew @ E
        den += rew.sum() * (t + 1)
    return theta + num / (den + 1e-12)


def python_iteration(theta, M, T, rng: random.Random):
    """The same with a Python loop over rollouts and steps (the thesis's code's shape)."""
    num0 = num1 = den = 0.0
    for _ in range(M):
        x0, x1, E0, E1 = 1.0 + 0.01 * rng.gauss(0, 1), 0.0, 0.0, 0.0
        for t in range(T):
            e0, e1 = SIG * rng.gauss(0, 1), SIG * rng.gauss(0, 1)
            E0 += e0
            E1 += e1
            u = 1.0 / (1.0 + math.exp(-((theta[0] + e0) * x0 + (theta[1] + e1) * x1))) - 0.5
            x1 = x1 - u + NOISE * rng.gauss(0, 1)
            x0 = x0 - 0.1 * x1 + NOISE * rng.gauss(0, 1)
            rew = math.exp(-0.5 * (x0 * x0 + x1 * x1) / 0.03 ** 2)
            num0 += rew * E0
            num1 += rew * E1
            den += rew * (t + 1)
    return (theta[0] + num0 / (den + 1e-12), theta[1] + num1 / (den + 1e-12))


def build_c() -> Path | None:
    if not C_SOURCE.is_file() or shutil.which("gcc") is None:
        return None
    exe = Path(tempfile.gettempdir()) / "mcem_jax_synthetic_limit"
    subprocess.run(["gcc", "-O3", "-march=native", "-fopenmp", "-o", str(exe), str(C_SOURCE),
                    "-lm"], check=True)
    return exe


def c_iteration_s(exe: Path, M: int, iters: int, threads: int) -> float:
    out = subprocess.run([str(exe), str(M), str(T), str(iters)], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": str(threads)}, check=True).stdout
    return float(re.search(r"([\d.]+) ms/iter", out).group(1)) / 1e3


# --- sections ----------------------------------------------------------------------------------

def bench_synthetic(args, rec):
    exe = build_c()
    threads = os.cpu_count() or 1
    rows = []
    for m in SIZES if not args.quick else SIZES[:4]:
        fn, fargs, _ = synthetic_update(m)
        compile_s, jax_s, jax_times, _ = jax_timing(fn, fargs, args.repeats)
        _, old_s, _, _ = jax_timing(*old_update(m), args.repeats)
        rng = np.random.default_rng(0)
        reps = args.repeats if m <= 4096 else max(3, args.repeats // 2)
        np_s, np_times = median_time(lambda: numpy_iteration(THETA0, m, T, rng), reps)
        py_s = None
        if m in PY_SIZES:
            py_rng = random.Random(0)
            py_s, _ = median_time(lambda: python_iteration(THETA0, m, T, py_rng), 3)
        c_s = c1_s = None
        if exe is not None:
            iters = max(5, int(2000 / m) + 5)
            c_s = float(np.median([c_iteration_s(exe, m, iters, threads) for _ in range(5)]))
            c1_s = float(np.median([c_iteration_s(exe, m, iters, 1) for _ in range(3)]))
        row = dict(m=m, T=T, compile_s=compile_s, jax_s=jax_s, jax_times=jax_times,
                   jax_old_s=old_s, numpy_s=np_s, python_s=py_s, c_s=c_s, c_threads=threads,
                   c1_s=c1_s, jax_steps_per_s=m * T / jax_s)
        rows.append(row)
        print(f"synthetic m={m}: default {jax_s * 1e3:.2f} ms (compile {compile_s:.2f} s), old "
              f"default {old_s * 1e3:.2f} ms, numpy {np_s * 1e3:.2f} ms, python "
              f"{py_s and py_s * 1e3}, C {c_s and c_s * 1e3} ms ({threads} threads), C 1 "
              f"thread {c1_s and c1_s * 1e3}", flush=True)
    rec["synthetic"] = rows


TARGET_M = 4096
TARGET_ROUNDS = 7


def floor_update(M: int, T_max: int = T):
    """What XLA:CPU can do with this problem at all: the C program's work written by hand in JAX,
    rollouts as the minor axis of every array (no vmap), the 4 normals of a step from one
    counter hash, no horizons, masks or statistics beyond the two sums. Not the engine."""
    from jax import lax

    from mcem_jax.core.prng import _fmix

    u32 = jnp.uint32

    def normal(bits):
        f = lax.bitcast_convert_type((bits >> 9) | u32(0x3F800000), jnp.float32) - 1.0
        return np.float32(np.sqrt(2.0)) * lax.erf_inv(jnp.maximum(-0.99999994, 2 * f - 0.99999994))

    def update(theta, seed):
        lane = jnp.arange(M, dtype=u32)
        lane_key = _fmix(lane * u32(0x9E3779B9) ^ seed)

        def body(c, t):
            x0, x1, E0, E1, n0, n1, den = c
            base = lane_key + t.astype(u32) * u32(0x85EBCA77)
            z = normal(_fmix(base[None, :] + jnp.arange(4, dtype=u32)[:, None] * u32(0x27D4EB2F)))
            e0, e1 = SIG * z[0], SIG * z[1]
            E0, E1 = E0 + e0, E1 + e1
            u = jax.nn.sigmoid((theta[0] + e0) * x0 + (theta[1] + e1) * x1) - 0.5
            x1 = x1 - u + NOISE * z[2]
            x0 = x0 - 0.1 * x1 + NOISE * z[3]
            r = jnp.exp(-0.5 * (x0 * x0 + x1 * x1) / 0.03 ** 2)
            return (x0, x1, E0, E1, n0 + r * E0, n1 + r * E1, den + r * (t + 1)), None

        zero = jnp.zeros(M, jnp.float32)
        c, _ = lax.scan(body, (1.0 + zero, zero, zero, zero, zero, zero, zero),
                        jnp.arange(T_max))
        return theta + jnp.stack([c[4].sum(), c[5].sum()]) / (c[6].sum() + 1e-12)

    return update, (jnp.asarray(THETA0, jnp.float32), jnp.uint32(7))


SMALL_M = 64


def bench_targets(args, rec):
    """The project's speed targets, in rounds: each round times the default update and the old
    default at m = 4096, the C program (all cores), NumPy, and at m = 64 the default update
    against the C program on one thread, back to back, so every round's ratios share one load;
    beside them a hand-fused JAX program of the C program's work (``floor_update``): what
    XLA:CPU does with this problem without the engine's generality. The spread over rounds
    shows how far one measurement can be trusted on a shared machine."""
    exe = build_c()
    threads = os.cpu_count() or 1
    m = TARGET_M
    progs = {}
    fn, fargs, _ = synthetic_update(m)
    progs["default"] = (jax_timing(fn, fargs, 1)[3], fargs)
    fn, fargs = old_update(m)
    progs["old"] = (jax_timing(fn, fargs, 1)[3], fargs)
    fn, fargs = floor_update(m)
    progs["floor"] = (jax_timing(fn, fargs, 1)[3], fargs)
    fn, fargs, _ = synthetic_update(SMALL_M)
    progs["default_small"] = (jax_timing(fn, fargs, 1)[3], fargs)
    rng = np.random.default_rng(0)
    rounds = []
    for _ in range(TARGET_ROUNDS if not args.quick else 2):
        r = {name: median_time(lambda: jax.block_until_ready(c(*a)), args.repeats)[0]
             for name, (c, a) in progs.items()}
        r["c_s"] = (float(np.median([c_iteration_s(exe, m, 20, threads) for _ in range(3)]))
                    if exe else None)
        r["c1_small_s"] = (float(np.median([c_iteration_s(exe, SMALL_M, 200, 1)
                                            for _ in range(3)])) if exe else None)
        r["numpy_s"] = median_time(lambda: numpy_iteration(THETA0, m, T, rng), 3)[0]
        rounds.append(r)
        print(f"targets m={m}: default {r['default'] * 1e3:.2f} ms, old default "
              f"{r['old'] * 1e3:.2f} ms, hand-fused floor {r['floor'] * 1e3:.2f} ms, C "
              f"{r['c_s'] and r['c_s'] * 1e3} ms, numpy {r['numpy_s'] * 1e3:.2f} ms; m={SMALL_M}: "
              f"default {r['default_small'] * 1e3:.3f} ms, C 1 thread "
              f"{r['c1_small_s'] and r['c1_small_s'] * 1e3} ms", flush=True)
    rec["targets"] = dict(m=m, small_m=SMALL_M, threads=threads, rounds=rounds)


EVOSAX_SIZES = (50, 4096)


def black_box_update(m: int, name: str):
    """A black-box method's compiled update (``algo.name = name``, population ``m``, one
    ``T``-step rollout per candidate) on the synthetic problem at the C reference's settings:
    ``(fn, args)``."""
    run = load_runs(ROOT / "configs" / "synthetic.toml",
                    [f'algo.name="{name}"', f"algo.rollouts={m}", f"algo.H={T}",
                     f"algo.sigma={SIG}", f"env.noise={NOISE}", f"policy.theta0={list(THETA0)}"]
                    + (["algo.elite=0"] if name == "cem" else []))[0]
    alg = run.method.make(run.env, run.policy, run.config)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    return ((lambda s_, k, h: alg.update(s_, k, h)),
            (state, prng.key(0, run.prng), jax.tree.map(jnp.asarray, run.hparams)))


def bench_evosax(args, rec):
    """Against the JAX library a user would pick instead: one evosax generation (its SimpleES
    with CEM's settings, ``algo.name = "evosax:SimpleES"``: ask, fitness = one 100-step rollout
    per candidate without exploration, tell), the project's CEM on the same rollouts, and the
    default MCEM update (per-step exploration, m rollouts), side by side in rounds."""
    try:
        import evosax  # noqa: F401
    except ImportError:
        print("evosax: not installed (pip install evosax==0.3.2); section skipped", flush=True)
        return
    rows = []
    for m in EVOSAX_SIZES:
        progs = {}
        for name in ("mcem", "cem", "evosax:SimpleES"):
            fn, fargs = synthetic_update(m)[:2] if name == "mcem" else black_box_update(m, name)
            progs[name] = (jax_timing(fn, fargs, 1)[3], fargs)
        rounds = [{name: median_time(lambda: jax.block_until_ready(c(*a)), args.repeats)[0]
                   for name, (c, a) in progs.items()} for _ in range(3 if not args.quick else 1)]
        row = dict(m=m, T=T, rounds=rounds,
                   **{f"{k}_s": float(np.median([r[k] for r in rounds])) for k in progs},
                   mcem_over_evosax=float(np.median([r["mcem"] / r["evosax:SimpleES"]
                                                     for r in rounds])))
        rows.append(row)
        print(f"evosax m={m}: SimpleES generation {row['evosax:SimpleES_s'] * 1e3:.2f} ms, CEM "
              f"{row['cem_s'] * 1e3:.2f} ms, MCEM update {row['mcem_s'] * 1e3:.2f} ms "
              f"({row['mcem_over_evosax']:.2f}x the generation)", flush=True)
    rec["evosax"] = rows


# the commands of the steady-state table: (command, config, grid axes given on its command
# line, iterations N of the shorter training); C beside the synthetic ones
# (N large enough that the 3 N iterations of the difference outweigh the noise of the fixed
# costs: tracing, the cache's load, the final evaluation)
STEADY = (("mcem-jax run configs/synthetic.toml", "synthetic.toml", None, 200),
          ("mcem-jax sweep configs/noise_study.toml", "noise_study.toml", {}, 100),
          ("mcem-jax run configs/robba.toml", "robba.toml", None, 40),
          ("mcem-jax sweep configs/robba.toml --grid algo.gamma=0.98,0.99,0.995", "robba.toml",
           {"algo.gamma": [0.98, 0.99, 0.995]}, 20),
          ("mcem-jax run configs/helicopter.toml", "helicopter.toml", None, 1),
          ("mcem-jax sweep configs/helicopter_wind.toml", "helicopter_wind.toml", {}, 1))


PAIRS = 3          # interleaved (N, 4 N) pairs of the steady-state table
SPREAD = 1.5       # pairs further apart than this (max / min rate) are not judged


def steady_doubt(rates: list[float], c_per_s: float | None) -> str | None:
    """Why a steady-state rate from ``rates`` (one per pair) cannot be judged, or ``None``: a
    difference of two noisy walls with a small denominator can read anything (a loaded
    machine once printed 2322% of the C reference)."""
    if any(not np.isfinite(r) or r <= 0 for r in rates):
        return "a longer run was not slower than its shorter pair"
    if max(rates) > SPREAD * min(rates):
        return f"the pairs disagree ({min(rates):.3g} to {max(rates):.3g} steps/s)"
    if c_per_s and float(np.median(rates)) > c_per_s:
        return "above the C reference on every core, which no run here can be"
    return None


def bench_steady(args, rec):
    """The commands' steady state: ``mcem-jax run`` and ``mcem-jax sweep`` on the synthetic,
    RobBa and helicopter configs (a run trains its variants one by one, as ``run`` does; a
    sweep groups its points into programs as the sweep groups them), environment steps per
    second counting the exploring, evaluation and line-search steps; against the C reference's
    steps per second on the same batch of rollouts (all cores), where there is one (the
    synthetic problem). Steady state by difference: the same training for ``N`` and for ``4 N``
    iterations, ``(steps_4N - steps_N) / (wall_4N - wall_N)``, so compilation, the final
    evaluation and every other fixed cost cancel; after a warm-up training (the compilation
    cache filled), ``PAIRS`` interleaved pairs (N, then 4 N), a rate per pair, their median
    and spread. A rate the page cannot stand behind is marked, not judged
    (:func:`steady_doubt`): pairs that disagree, a longer run not slower, or more steps per
    second than the C reference on every core."""
    from mcem_jax.experiments.config import load_sweep_grid
    from mcem_jax.experiments.sweep import expand
    from mcem_jax.training.loop import train, train_grouped

    exe = build_c()
    threads = os.cpu_count() or 1
    rows = []
    commands = STEADY[:2] if args.quick else STEADY
    if args.match:      # these rows again, the others kept (each remeasured row stamped)
        commands = [c for c in commands if args.match in c[0]]
    for label, config, grid, short in commands:
        path = ROOT / "configs" / config
        short = max(1, short // 5) if args.quick else short
        got, pairs = {}, (2 if args.quick else PAIRS)
        for iters in [short] + [short, 4 * short] * pairs:     # the first: warm-up
            sets = [f"train.iterations={iters}"]
            if grid is None:                  # mcem-jax run: each variant trained on its own
                runs = load_runs(path, sets)
            else:
                runs = [run for _, run in expand(path, {**load_sweep_grid(path), **grid}, sets)]
            t = time.perf_counter()
            if grid is None:
                results, programs = [train(run, progress=False) for run in runs], len(runs)
            else:
                results, programs = train_grouped(runs, progress=False)
            wall = time.perf_counter() - t
            steps = 0
            for run, res in zip(runs, results):
                ev = run.eval_rollouts * run.eval_steps * run.seeds * (run.iterations + 1)
                steps += int(res["env_steps"][:, -1].sum()) + ev
            got.setdefault(iters, []).append((steps, wall))
        shorts, longs = got[short][1:], got[4 * short]           # the warm-up left out
        rates = [(s4 - s1) / (w4 - w1) if w4 > w1 else float("inf")
                 for (s1, w1), (s4, w4) in zip(shorts, longs)]
        (s1, _), (s4, _) = shorts[-1], longs[-1]
        w1, w4 = (float(np.median([w for _, w in v])) for v in (shorts, longs))
        per_s = float(np.median(rates))
        batch = sum(run.seeds * getattr(run.config, "rollouts", 0) for run in runs)
        c_per_s = None
        if exe and runs[0].env.name == "synthetic":
            c_s = float(np.median([c_iteration_s(exe, batch, 20, threads) for _ in range(3)]))
            c_per_s = batch * T / c_s
        rows.append(dict(case=label, runs=len(runs), programs=programs,
                         iterations=[short, 4 * short], steps=[s1, s4], wall_s=[w1, w4],
                         steps_per_s=per_s, pair_steps_per_s=rates, c_batch=batch,
                         c_steps_per_s=c_per_s, env=runs[0].env.name,
                         doubt=steady_doubt(rates, c_per_s)))
        if args.match:
            rows[-1]["commit"] = git_commit()
        print(f"steady {label}: {per_s:.3g} steps/s (pairs {min(rates):.3g}..{max(rates):.3g}; "
              f"{len(runs)} runs in {programs} program(s); {short} and {4 * short} iterations: "
              f"{w1:.2f} s, {w4:.2f} s); C on a batch of {batch}: "
              f"{c_per_s and f'{c_per_s:.3g}'} steps/s"
              + (f"; NOT JUDGED: {rows[-1]['doubt']}" if rows[-1]["doubt"] else ""), flush=True)
    if args.match:
        new = {r["case"]: r for r in rows}
        rows = [new.pop(r["case"], r) for r in rec.get("steady", [])] + list(new.values())
    rec["steady"] = rows


def bench_profile(args, rec):
    """The default update's parts at m = 4096: its rollouts alone, per-step random numbers of
    its generator alone, the dynamics with the noise given, and flat draws of the same
    numbers."""
    m = 4096
    fn, fargs, run = synthetic_update(m)
    _, full_s, _, _ = jax_timing(fn, fargs, args.repeats)
    from mcem_jax.core.rollout import rollouts
    from mcem_jax.core.statistics import em_reducer

    state, key, hp = fargs
    horizons = jnp.full((m,), T - 1, jnp.int32)

    def only_rollouts(theta, key, hp):
        keys = jax.random.split(key, m)
        stats, _ = rollouts(run.env, run.policy, theta, hp.sigma, horizons, keys, hp.env,
                            em_reducer(jnp.float32(1), jnp.float32(0.99),
                                       run.policy.channel_of_param, run.policy.n_params,
                                       run.env.num_rewards, jnp.float32), T_max=T)
        return stats

    _, roll_s, _, _ = jax_timing(only_rollouts, (state.theta, key, hp), args.repeats)

    def only_random(key):
        # the draws a rollout makes: per step one fold_in, one split and two normal draws
        def one(k):
            def body(c, t):
                kt = jax.random.fold_in(k, t)
                a, b = jax.random.split(kt)
                return c + jnp.sum(jax.random.normal(a, (2,))) + jnp.sum(
                    jax.random.normal(b, (2,))), None
            return jax.lax.scan(body, jnp.float32(0), jnp.arange(T))[0]
        return jax.vmap(one)(jax.random.split(key, m))

    _, rng_s, _, _ = jax_timing(only_random, (key,), args.repeats)

    def dynamics_only(theta, noise):
        # the same dynamics, policy and E-step with the random numbers given, not drawn
        def one(z):
            def body(c, zt):
                x0, x1, E, num, den, t = c
                e, k = SIG * zt[:2], NOISE * zt[2:]
                E = E + e
                u = jax.nn.sigmoid((theta[0] + e[0]) * x0 + (theta[1] + e[1]) * x1) - 0.5
                x1 = x1 - u + k[0]
                x0 = x0 - 0.1 * x1 + k[1]
                r = jnp.exp(-0.5 * (x0 * x0 + x1 * x1) / 0.03 ** 2)
                return (x0, x1, E, num + r * E, den + r * (t + 1), t + 1), None
            c0 = (jnp.float32(1), jnp.float32(0), jnp.zeros(2), jnp.zeros(2), jnp.float32(0),
                  jnp.float32(0))
            return jax.lax.scan(body, c0, z)[0][3]
        return jnp.sum(jax.vmap(one)(noise), 0)

    noise = jax.random.normal(key, (m, T, 4))
    _, dyn_s, _, _ = jax_timing(dynamics_only, (state.theta, noise), args.repeats)
    n = m * T * 4                       # the normals a rollout batch needs: 4 per step
    tkey = jax.random.key(0)            # threefry, JAX's own
    _, bits_s, _, _ = jax_timing(lambda k: jax.random.bits(k, (n,)), (tkey,), args.repeats)
    _, normal_s, _, _ = jax_timing(lambda k: jax.random.normal(k, (n,)), (tkey,), args.repeats)

    def hash_bits(seed):
        # a murmur3-finaliser counter hash: what a cheaper (non-cryptographic) generator costs
        h = jnp.arange(n, dtype=jnp.uint32) * jnp.uint32(0x9E3779B9) + seed
        h = (h ^ (h >> 16)) * jnp.uint32(0x85EBCA6B)
        h = (h ^ (h >> 13)) * jnp.uint32(0xC2B2AE35)
        return h ^ (h >> 16)

    _, hash_s, _, _ = jax_timing(hash_bits, (jnp.uint32(7),), args.repeats)
    rec["profile"] = dict(m=m, T=T, update_s=full_s, rollouts_s=roll_s, random_s=rng_s,
                          dynamics_given_noise_s=dyn_s, flat_bits_s=bits_s,
                          flat_normal_s=normal_s, hash_bits_s=hash_s)
    print(f"profile m={m}: update {full_s * 1e3:.2f} ms, rollouts {roll_s * 1e3:.2f} ms, random "
          f"numbers alone {rng_s * 1e3:.2f} ms, dynamics with the noise given "
          f"{dyn_s * 1e3:.2f} ms", flush=True)


OVERHEAD_SIZES = (16, 64, 256, 1024)
# every built-in environment that runs in JAX, through a config (and settings) that reach it
OVERHEAD_ENVS = (("synthetic", "synthetic.toml", ()),
                 ("movement_primitive", "movement_primitive.toml", ()),
                 ("robba", "robba.toml", ()),
                 ("robba_mjx", "robba.toml", ('env.name="robba_mjx"',)),
                 ("helicopter_channels", "helicopter.toml", ()),
                 ("brax:inverted_pendulum", "brax_inverted_pendulum.toml", ()))
OVERHEAD_ENV_M = 64


def env_update(config: str, sets=(), m: int = OVERHEAD_ENV_M):
    """A plain MCEM update (per-step exploration, no line search, elite, reuse) of a config's
    environment at ``m`` rollouts: ``(fn, args, run)``."""
    run = load_runs(ROOT / "configs" / config,
                    list(sets) + ['algo.name="mcem"', f"algo.rollouts={m}", "algo.elite=0",
                                  'algo.line_search="off"', "algo.reuse=0",
                                  'algo.exploration="step"'])[0]
    alg = make_em(run.env, run.policy, run.config)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    hp = jax.tree.map(jnp.asarray, run.hparams)
    return (lambda s, k, h: alg.update(s, k, h)), (state, prng.key(0, run.prng), hp), run


def bench_overhead(args, rec):
    """Why small batches miss the C program: the default update's time per step at m = 16 ...
    1024: ``a``, the time per step of the smallest batch (what a step costs whatever the
    batch: the kernels XLA:CPU runs), and ``b``, the cost of one more rollout-step between the
    two largest, with the kernels a step runs (``scripts/hlo_kernels.py``); then the kernels a
    step of every built-in environment's plain MCEM update at m = 64, every update run for all
    its ``T_max`` steps."""
    import hlo_kernels

    from mcem_jax.core.rollout import steps_per_iteration
    rows = []
    for m in OVERHEAD_SIZES:
        fn, fargs, run = synthetic_update(m)
        _, s_, _, compiled = jax_timing(fn, fargs, args.repeats)
        steps = int(compiled(*fargs)[1].env_steps)
        rows.append(dict(m=m, update_s=s_, env_steps=steps,
                         kernels_per_step=hlo_kernels.kernels_per_step(
                             compiled.as_text(), steps_per_iteration(run.env, m))))
    # the smallest batch's time per step is the floor a step costs; the largest two give the
    # cost of one more rollout-step (the loop runs at most T steps)
    a = rows[0]["update_s"] / T
    b = (rows[-1]["update_s"] - rows[-2]["update_s"]) / T / (rows[-1]["m"] - rows[-2]["m"])
    envs = []
    for name, config, sets in OVERHEAD_ENVS[:1] if args.quick else OVERHEAD_ENVS:
        try:
            fn, fargs, run = env_update(config, sets)
        except Exception as e:                # brax or mujoco missing: say so, measure the rest
            print(f"overhead: {name} skipped ({type(e).__name__}: {e})", flush=True)
            continue
        fresh = lambda *a, fn=fn: fn(*a)      # noqa: E731 -- traced apart from other programs
        with full_length_rollouts():
            compiled = jax.jit(fresh).lower(*fargs).compile()
        t = time.perf_counter()
        jax.block_until_ready(compiled(*fargs))
        once = time.perf_counter() - t
        s_, _ = median_time(lambda: jax.block_until_ready(compiled(*fargs)),
                            args.repeats if once < 1 else 2)
        unroll = steps_per_iteration(run.env, OVERHEAD_ENV_M)
        envs.append(dict(env=name, config=config, m=OVERHEAD_ENV_M, T_max=run.config.T_max,
                         update_s=s_, unroll=unroll,
                         kernels_per_step=hlo_kernels.kernels_per_step(compiled.as_text(),
                                                                       unroll)))
        print(f"overhead: {name}, m = {OVERHEAD_ENV_M}: {envs[-1]['kernels_per_step']:.1f} "
              f"kernels a step, {s_ / run.config.T_max * 1e6:.1f} us a step", flush=True)
    rec["overhead"] = dict(rows=rows, T=T, fixed_per_step_s=float(a), per_rollout_step_s=float(b),
                           envs=envs)
    print(f"overhead: {a * 1e6:.2f} us per step whatever the batch, {b * 1e9:.2f} ns per "
          f"rollout-step; kernels a step {[round(r['kernels_per_step'], 1) for r in rows]}",
          flush=True)


def helicopter_update(m: int, rng_block: int | None = None, rollout_axis: str | None = None,
                      gen: str | None = None):
    """The helicopter's compiled-update function and its arguments (the defaults unless
    given)."""
    sets = [f"algo.rollouts={m}", "algo.T_max=600", "algo.elite=0", "algo.line_search=\"off\""]
    sets += [f"algo.rng_block={rng_block}"] if rng_block is not None else []
    sets += [f"algo.rollout_axis=\"{rollout_axis}\""] if rollout_axis is not None else []
    sets += [f"train.prng=\"{gen}\""] if gen is not None else []
    run = load_runs(ROOT / "configs" / "fig3_11.toml", sets)[0]
    alg = make_em(run.env, run.policy, run.config)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    hp = jax.tree.map(jnp.asarray, run.hparams)
    return (lambda st, k, h: alg.update(st, k, h)), (state, prng.key(0, run.prng), hp), run


def bench_helicopter(args, rec):
    rows = []
    for m in ([64, 256, 1024, 4096] if not args.quick else [64, 256]):
        reps = max(3, args.repeats // 2) if m >= 1024 else args.repeats
        fn, fargs, run = helicopter_update(m)
        compile_s, s, times, _ = jax_timing(fn, fargs, reps)
        fn, fargs, _ = helicopter_update(m, **OLD)
        old_s = jax_timing(fn, fargs, reps)[1]
        # the same work without JAX (scripts/reference/numpy_helicopter.py), float64
        rng, sigma = np.random.default_rng(0), np.asarray(run.hparams.sigma, float)
        theta0 = np.asarray(run.theta0, float)
        np_s, _ = median_time(lambda: numpy_helicopter.numpy_iteration(theta0, sigma, m, 600, rng),
                              3 if m <= 1024 else 2)
        py_s = (median_time(lambda: numpy_helicopter.python_iteration(theta0, sigma, m, 600, rng),
                            1)[0] if m in HELI_PY_SIZES and not args.quick else None)
        rows.append(dict(m=m, T=600, compile_s=compile_s, jax_s=s, jax_times=times,
                         jax_steps_per_s=m * 600 / s, jax_old_s=old_s, numpy_s=np_s,
                         python_s=py_s))
        print(f"helicopter m={m}: {s * 1e3:.1f} ms per update, {m * 600 / s:.3g} steps/s "
              f"(compile {compile_s:.2f} s); old default {old_s * 1e3:.1f} ms; "
              f"numpy {np_s * 1e3:.0f} ms, python loop {py_s and py_s * 1e3} ms", flush=True)
    rec["helicopter"] = rows


def bench_layout(args, rec):
    """``algo.rollout_axis`` "first" against "last", timed side by side in 3 rounds: the
    synthetic problem (state of 2) and the helicopter (state of 20), each with the default
    random numbers and with both opt-in ones. The evidence for the default."""
    cases = ([("synthetic", m) for m in (256, 1024, 4096, 16384)]
             + [("helicopter", m) for m in (256, 1024)])
    if args.quick:
        cases = [("synthetic", 256), ("helicopter", 64)]
    build = {"synthetic": lambda m, blk, ax, gen: synthetic_update(m, rng_block=blk,
                                                                   rollout_axis=ax, gen=gen),
             "helicopter": lambda m, blk, ax, gen: helicopter_update(m, blk, ax, gen)}
    rows = []
    for env, m in cases:
        reps = 3 if env == "helicopter" or m >= 16384 else args.repeats
        for label, blk, gen in (("default", 0, "threefry"), ("both", BLOCK, "hash")):
            progs = {}
            for axis in ("first", "last"):
                fn, fargs, _ = build[env](m, blk, axis, gen)
                progs[axis] = (jax_timing(fn, fargs, 1)[3], fargs)
            rounds = [{axis: median_time(lambda: jax.block_until_ready(c(*a)), reps)[0]
                       for axis, (c, a) in progs.items()} for _ in range(3)]
            row = dict(env=env, m=m, random=label,
                       first_s=float(np.median([r["first"] for r in rounds])),
                       last_s=float(np.median([r["last"] for r in rounds])),
                       last_over_first=float(np.median([r["last"] / r["first"] for r in rounds])))
            rows.append(row)
            print(f"layout {env} m={m} {label}: first {row['first_s'] * 1e3:.2f} ms, last "
                  f"{row['last_s'] * 1e3:.2f} ms ({row['last_over_first']:.2f}x)", flush=True)
    rec["layout"] = rows


def bench_robba(args, rec):
    """One MCEM update of RobBa's analytic model (T_max = 200, RK4 x 4 and the Kalman filter a
    step) and of its MJX model (10 MuJoCo steps a period, through the brax adapter)."""
    rows = []
    # MJX with contacts on a CPU: about 6 s per update already at m = 64
    for env_name, sizes in (("robba", [64, 256, 1024, 4096]), ("robba_mjx", [64])):
        for m in (sizes if not args.quick else sizes[:2]):
            run = load_runs(ROOT / "configs" / "robba.toml",
                            [f'env.name="{env_name}"', f"algo.rollouts={m}"])[0]
            alg = make_em(run.env, run.policy, run.config)
            state = alg.init(jnp.asarray(run.theta0, jnp.float32))
            hp = jax.tree.map(jnp.asarray, run.hparams)
            reps = args.repeats if m <= 256 and env_name == "robba" else 3
            compile_s, s, times, _ = jax_timing(lambda st, k, h: alg.update(st, k, h),
                                                (state, prng.key(0, run.prng), hp), reps)
            np_s = py_s = None
            if env_name == "robba":       # the same work without JAX (scripts/reference/numpy_robba.py)
                rng, sigma = np.random.default_rng(0), np.asarray(run.hparams.sigma, float)
                theta0 = np.asarray(run.theta0, float)
                np_s = median_time(lambda: numpy_robba.numpy_iteration(theta0, sigma, m, 200,
                                                                       rng), 3)[0]
                if m in ROBBA_PY_SIZES and not args.quick:
                    py_s = median_time(lambda: numpy_robba.python_iteration(
                        theta0, sigma, m, 200, rng), 1)[0]
            rows.append(dict(env=env_name, m=m, T=200, compile_s=compile_s, jax_s=s,
                             jax_times=times, jax_steps_per_s=m * 200 / s, numpy_s=np_s,
                             python_s=py_s))
            print(f"{env_name} m={m}: {s * 1e3:.1f} ms per update, {m * 200 / s:.3g} steps/s "
                  f"(compile {compile_s:.2f} s); numpy {np_s and np_s * 1e3} ms, python loop "
                  f"{py_s and py_s * 1e3} ms", flush=True)
    rec["robba"] = rows


def peak_bytes(fn, fargs) -> tuple[int, object]:
    """Arguments + outputs + temporaries - aliased, from XLA's ``memory_analysis()``."""
    mem = jax.jit(fn).lower(*fargs).compile().memory_analysis()
    return (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
            - mem.alias_size_in_bytes), mem


def bench_memory(args, rec):
    rows = []
    for T_max in [100, 1000, 10000]:
        fn, fargs, _ = synthetic_update(1024, T_max)          # the default: blocked draws
        total, mem = peak_bytes(fn, fargs)
        fn, fargs, _ = synthetic_update(1024, T_max, rng_block=0)
        blocked, _ = peak_bytes(fn, fargs)
        rows.append(dict(m=1024, T_max=T_max, temp_bytes=mem.temp_size_in_bytes,
                         argument_bytes=mem.argument_size_in_bytes,
                         output_bytes=mem.output_size_in_bytes, peak_bytes=total,
                         block_peak_bytes=blocked))
        print(f"memory m=1024 T_max={T_max}: peak {total / 2 ** 20:.3f} MiB "
              f"(temporaries {mem.temp_size_in_bytes / 2 ** 20:.3f} MiB); rng_block=0 "
              f"{blocked / 2 ** 20:.3f} MiB", flush=True)
    rec["memory"] = rows


def bench_gym_workers(args, rec):
    """gymnasium rollouts (Swimmer-v5, a linear policy, 40 rollouts x 500 steps) flown by one
    process against ``env.workers = 2`` processes, alternating, 3 rounds: steps per second."""
    from mcem_jax.envs.gymnasium_adapter import GymParams
    from mcem_jax.experiments.registry import get_env

    env = get_env("gymnasium:Swimmer-v5")
    ext, m, T = env.external, 40, 500 if not args.quick else 100
    rng = np.random.default_rng(0)
    params = 0.3 * rng.normal(size=(m, 1, env.obs_size * env.action_size))
    shape = (m, env.action_size, env.obs_size)
    act = lambda th, obs: np.einsum("mao,mo->ma", th.reshape(shape), obs)
    rates = {1: [], 2: []}
    try:
        for W in (1, 2):                                  # start the workers, warm up
            ext.fly(act, params, np.full(m, T - 1), 10, 0, GymParams(workers=W))
        for _ in range(3):
            for W in (1, 2):
                t = time.perf_counter()
                _, mask, _, _ = ext.fly(act, params, np.full(m, T - 1), T, 0,
                                        GymParams(workers=W))
                rates[W].append(float(mask.sum()) / (time.perf_counter() - t))
    finally:
        ext.close()
    ratio = float(np.median(np.array(rates[2]) / np.array(rates[1])))
    rec["gym_workers"] = dict(env="Swimmer-v5", m=m, T=T, serial=rates[1], workers2=rates[2],
                              ratio=ratio)
    print(f"gymnasium workers: {np.median(rates[1]):.0f} -> {np.median(rates[2]):.0f} steps/s, "
          f"{ratio:.2f}x", flush=True)


FLIGHT_TASKS = ("Swimmer-v5", "HalfCheetah-v5", "Hopper-v5")
FLIGHT_BACKENDS = ("sync", "async", "pool", "envpool1", "envpool2", "ray2")


def _async_vector(env_id: str, m: int):
    """gymnasium's ``AsyncVectorEnv``: one process a copy, started by ``forkserver`` (not
    ``fork``: JAX's threads), observations in shared memory."""
    import gymnasium as gym

    return gym.vector.AsyncVectorEnv([lambda: gym.make(env_id)] * m, context="forkserver",
                                     shared_memory=True)


def bench_flights(args, rec):
    """A plan's rollouts flown outside JAX (``mcem_jax/training/flights.py``), the engine's
    flyer with a linear policy called on every copy at once, on Swimmer, HalfCheetah and
    Hopper: gymnasium's sync vector in one process, gymnasium's ``AsyncVectorEnv``, the
    engine's two worker processes (``flights.workers = 2``), EnvPool's port on 1 and 2
    threads (``envpool:ID``), and 2 local Ray actors (``flights.backend = "ray"``), in
    alternating rounds: environment steps per second (steps taken, episodes that end early
    counted to their end). Ray's per-plan overhead is a 1-step plan's time; from it and one
    actor's rate, the steps/s of 16 and 64 actors is estimated."""
    from mcem_jax.envs.gymnasium_adapter import GymParams
    from mcem_jax.experiments.registry import get_env, get_policy
    from mcem_jax.training.driver import ExternalFlyer
    from mcem_jax.training.flights import Flights, RayFlyer, estimate

    m, T = 16, (1000 if not args.quick else 100)
    rounds = 3
    rows = []
    for task in FLIGHT_TASKS:
        env = get_env(f"gymnasium:{task}")
        pool = get_env(f"envpool:{task}")
        policy = get_policy(env, "linear")
        rng = np.random.default_rng(0)
        params = 0.1 * rng.normal(size=(m, 1, policy.n_params)).astype(np.float32)
        horizons = np.full(m, T - 1)
        act = ExternalFlyer.acting(policy)(None)
        hp = GymParams()
        ray_flyer = RayFlyer(env, policy, Flights("ray", 2))
        async_ext = dataclasses.replace(env.external, _vectors={})
        async_ext._vectors[(m, 1)] = _async_vector(task, m)

        returns = {}

        def fly(backend, steps=T):
            got = _fly(backend, steps)
            if steps == T:
                returns[backend] = got[2]
            return int(got[1].sum())

        def _fly(backend, steps):
            if backend == "ray2":
                got = ray_flyer._rows(params, horizons, steps, 0, hp, None)
            elif backend == "async":
                got = async_ext.fly_rows(act, params, horizons, steps, 0, hp, 1)
            elif backend.startswith("envpool"):
                got = pool.external.fly_rows(act, params, horizons, steps, 0, hp,
                                             int(backend[-1]))
            else:
                got = env.external.fly_rows(act, params, horizons, steps, 0, hp,
                                            2 if backend == "pool" else 1)
            return got

        rates = {b: [] for b in FLIGHT_BACKENDS}
        try:
            for b in FLIGHT_BACKENDS:                  # start processes, actors; warm up
                fly(b, 10)
            for _ in range(rounds):
                for b in FLIGHT_BACKENDS:
                    t = time.perf_counter()
                    n = fly(b)
                    rates[b].append(n / (time.perf_counter() - t))
            one_step = {b: [] for b in ("sync", "ray2")}
            for _ in range(7):
                for b in one_step:
                    t = time.perf_counter()
                    fly(b, 1)
                    one_step[b].append(time.perf_counter() - t)
        finally:
            ray_flyer.close()
            for ext in (env.external, pool.external, async_ext):
                ext.close()
        med = {b: float(np.median(v)) for b, v in rates.items()}
        ratio = {b: float(np.median(np.array(rates[b]) / np.array(rates["sync"])))
                 for b in FLIGHT_BACKENDS}
        overhead = float(np.median(one_step["ray2"]) - np.median(one_step["sync"]))
        est = {str(c): estimate(med["sync"], c, T, max(overhead, 0.0), c) for c in (16, 64)}
        gym_R, pool_R = returns["sync"], returns["envpool1"]
        same = all(np.array_equal(returns[b], gym_R) for b in ("async", "pool", "ray2"))
        rows.append(dict(task=task, m=m, T=T, rates=rates, median=med, ratio=ratio,
                         ray_overhead_s=overhead, estimate=est, gym_same=bool(same),
                         pool_same=bool(np.array_equal(returns["envpool2"], pool_R)),
                         gym_return=[float(np.mean(gym_R)), float(np.std(gym_R))],
                         envpool_return=[float(np.mean(pool_R)), float(np.std(pool_R))],
                         # the difference of the means in standard errors
                         z=float((np.mean(pool_R) - np.mean(gym_R)) / max(np.sqrt(
                             (np.var(pool_R, ddof=1) + np.var(gym_R, ddof=1)) / m), 1e-12))))
        print(f"flights {task}: " + ", ".join(f"{b} {med[b]:.0f}/s ({ratio[b]:.2f}x)"
                                              for b in FLIGHT_BACKENDS)
              + f"; Ray's overhead a plan {overhead * 1e3:.1f} ms", flush=True)
    import ray
    ray.shutdown()
    rec["flights"] = dict(rows=rows, rounds=rounds)


def bench_flight_costs(args, rec):
    """Where a step flown outside JAX goes, on HalfCheetah-v5 in gymnasium's sync vector (16
    rollouts of 1000 steps, one process): the engine's flyer with a linear policy and with
    ARS's MLP (16 tanh), each at parameters 0.1 N(0, 1); the same actions replayed with no
    policy call (the simulator alone, for what each policy did); and a bang-bang gait
    (``sign(sin(0.3 t + j))`` on joint ``j``), replayed the same way. Alternating rounds:
    steps per second (median). The policy's share of a step is ``1/flown - 1/replayed``; what
    the simulator costs per step is read across the replays."""
    from mcem_jax.envs.gymnasium_adapter import GymParams
    from mcem_jax.experiments.registry import get_env, get_policy
    from mcem_jax.training.driver import ExternalFlyer

    m, T, rounds = 16, (1000 if not args.quick else 100), 3
    env = get_env("gymnasium:HalfCheetah-v5")
    ext, hp, horizons = env.external, GymParams(), np.full(m, T - 1)
    rng = np.random.default_rng(0)
    policies = {"linear": get_policy(env, "linear"),
                "mlp": get_policy(env, "mlp", hidden=[16], squash="tanh")}
    params = {k: 0.1 * rng.normal(size=(m, 1, p.n_params)).astype(np.float32)
              for k, p in policies.items()}
    acts = {k: ExternalFlyer.acting(p)(None) for k, p in policies.items()}
    n_act = np.asarray(ext.low).shape[0]
    t_idx = np.arange(T)[None, :, None]
    replays = {"gait": np.sign(np.sin(0.3 * t_idx + np.arange(n_act)[None, None, :]))
               .repeat(m, axis=0).astype(np.float32)}

    def flown(k):
        seen = []

        def act(p, obs):
            u = np.asarray(acts[k](p, obs))
            seen.append(u)
            return u
        _, mask, _, _ = ext.fly_rows(act, params[k], horizons, T, 0, hp, 1)
        replays[k] = np.stack(seen, axis=1)            # (m, T, a): what was sent each step
        return int(mask.sum())

    def replayed(k):
        _, mask, _, _ = ext.fly_rows(lambda p, obs: p, replays[k], horizons, T, 0, hp, 1)
        return int(mask.sum())

    cases = {"linear": lambda: flown("linear"), "mlp": lambda: flown("mlp"),
             "linear_replay": lambda: replayed("linear"), "mlp_replay": lambda: replayed("mlp"),
             "gait_replay": lambda: replayed("gait")}
    rates = {c: [] for c in cases}
    try:
        for f in cases.values():                       # warm up (and record the actions)
            f()
        for _ in range(rounds):
            for c, f in cases.items():
                t = time.perf_counter()
                n = f()
                rates[c].append(n / (time.perf_counter() - t))
    finally:
        ext.close()
    med = {c: float(np.median(v)) for c, v in rates.items()}
    us = lambda r: 1e6 / r
    rec["flight_costs"] = dict(
        task="HalfCheetah-v5", m=m, T=T, rounds=rounds, rates=rates, median=med,
        policy_us={k: us(med[k]) - us(med[f"{k}_replay"]) for k in policies})
    print("flight costs: " + ", ".join(f"{c} {med[c]:.0f}/s" for c in cases), flush=True)


FLIGHT_TRAINING = (("local, 1 process", ["flights.workers=1"]),
                   ("local, flights.workers = 2", ["flights.workers=2"]),
                   ("Ray, 2 local actors", ["flights.backend=\"ray\"", "flights.workers=2"]))


def bench_flights_training(args, rec):
    """configs/locomotion.toml's PoWER on HalfCheetah-v5 (16 rollouts of 1000 steps, 1 seed),
    trained as ``mcem-jax run`` trains it on each flights backend: environment steps per
    second of the whole training in steady state, ``(steps_6 - steps_2) / (wall_6 - wall_2)``
    (6 and 2 iterations, so compiling and the final evaluation cancel), the exploring and
    evaluation steps counted."""
    from mcem_jax import train
    from mcem_jax.experiments.config import load_runs

    import tomllib

    task = "HalfCheetah-v5"
    raw = tomllib.loads((ROOT / "configs" / "locomotion.toml").read_text())
    power = raw.pop("variants")["power"]
    raw["algo"].update(power["algo"])
    # HalfCheetah's transform for PoWER, as scripts/compare_locomotion.py sets it
    raw["env"].update(name=f"gymnasium:{task}", reward_exp=1.0)
    raw["train"].update(seeds=1)
    rows = []
    for label, sets in FLIGHT_TRAINING:
        got = {}
        for iters in (2, 2, 6):                      # the first: warm-up (compile, start)
            run = load_runs(raw, sets + [f"train.iterations={iters}"])[0]
            t = time.perf_counter()
            res = train(run, progress=False)
            wall = time.perf_counter() - t
            evals = (iters + 1) * run.eval_rollouts * run.eval_steps
            got[iters] = (float(res["env_steps"][0, -1]) + evals, wall)
        rate = (got[6][0] - got[2][0]) / (got[6][1] - got[2][1])
        rows.append(dict(backend=label, steps_per_s=rate))
        print(f"flights training {task} {label}: {rate:.0f} steps/s", flush=True)
    import ray
    ray.shutdown()
    rec["flights_training"] = dict(task=task, rows=rows)


SCALING_HIDDEN = [2, 25, 250, 2500]      # an mlp of 4 h + 1 parameters on the synthetic problem


def _scaling_cell(h: int, m: int, repeats: int, chunk: int | None = None) -> dict:
    """One cell of the scaling table: the update's median time, compile time and peak memory
    (XLA's buffers), and the chunk it flew its rollouts in."""
    algo = {"name": "mcem", "rollouts": m, "T_max": T, "sigma": 0.05}
    if chunk is not None:
        algo["chunk"] = chunk
    run = load_runs({"env": {"name": "synthetic"}, "policy": {"name": "mlp", "hidden": [h]},
                     "algo": algo})[0]
    alg = run.method.make(run.env, run.policy, run.config)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    hp = jax.tree.map(jnp.asarray, run.hparams)
    fargs = (state, prng.key(0, run.prng), hp)
    compile_s, s_, times, compiled = jax_timing(alg.update, fargs, repeats)
    mem = compiled.memory_analysis()
    total = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
             - mem.alias_size_in_bytes)
    d = run.policy.n_params
    return dict(d=d, m=m, update_s=s_, times=times, compile_s=compile_s, peak_bytes=total,
                chunk=auto_chunk(m, d) if chunk is None else chunk)


# cells the engine chunks are timed as one batch too, up to this many rollout-parameters
SCALING_ONE_BATCH = 1 << 24


def bench_scaling(args, rec):
    """The update's time, peak memory and compile time against the number of parameters ``d``
    (an ``mlp`` policy, one hidden layer of ``h``: ``d = 4 h + 1``) and of rollouts ``m``:
    MCEM with exploration per step, 100 steps, on the synthetic problem; where the engine
    flies the rollouts in chunks (``rollout.auto_chunk``), the same update as one batch
    (``algo.chunk = 0``) beside, up to ``m d = 2^24``."""
    rows = []
    ms = [64, 256, 1024, 4096] if not args.quick else [64, 256]
    for h in SCALING_HIDDEN if not args.quick else SCALING_HIDDEN[:2]:
        for m in ms:
            reps = 3 if h * m >= 2500 * 1024 else max(3, args.repeats)
            row = _scaling_cell(h, m, reps)
            if row["chunk"] and row["d"] * m <= SCALING_ONE_BATCH:
                one = _scaling_cell(h, m, 3, chunk=0)
                row["one_batch"] = {k: one[k] for k in ("update_s", "times", "compile_s",
                                                        "peak_bytes")}
            rows.append(row)
            print(f"scaling d={row['d']} m={m} (chunk {row['chunk']}): "
                  f"{row['update_s'] * 1e3:.1f} ms, compile {row['compile_s']:.2f} s, peak "
                  f"{row['peak_bytes'] / 2 ** 20:.1f} MiB" + (
                      f"; one batch {row['one_batch']['update_s'] * 1e3:.1f} ms, compile "
                      f"{row['one_batch']['compile_s']:.2f} s" if "one_batch" in row else ""),
                  flush=True)
    rec["scaling"] = dict(rows=rows, device=jax.default_backend())


def bench_latency(args, rec):
    """``mcem-jax run configs/synthetic.toml`` whole, cold and warm (medians of
    ``--processes`` pairs of fresh processes)."""
    tries = [_first_iteration_pair(str(ROOT / "configs" / "synthetic.toml"), [])
             for _ in range(args.processes)]
    bad = [t["error"] for t in tries if "error" in t]
    if bad:
        raise RuntimeError(f"latency: mcem-jax run configs/synthetic.toml failed: {bad[0]}")
    rows = {}
    for label in ("cold", "warm"):
        rows[label] = {k: float(np.median([t[label][k] for t in tries]))
                       for k in ("wall_s", "first_iteration_s")}
        rows[label]["processes"] = len(tries)
        print(f"latency {label} cache: mcem-jax run {rows[label]['wall_s']:.2f} s, first "
              f"iteration {rows[label]['first_iteration_s']:.2f} s", flush=True)
    rec["latency"] = rows


COMPILE_METHODS = ["mcem", "power", "reinforce", "gpomdp", "enac", "fd", "cem", "evosax:CMA_ES"]


def _first_iteration_pair(config: str, extra: list[str]) -> dict:
    """``mcem-jax run config *extra`` in a fresh process with an empty compilation cache
    (cold), then again with the cache that run filled (warm): the first iteration each reports
    (the slowest variant's) and the process's wall time; or ``{"error": ...}``."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "MCEM_JAX_CACHE_DIR": str(Path(tmp) / "cache")}
        out = {}
        for kind in ("cold", "warm"):
            t = time.perf_counter()
            done = subprocess.run([sys.executable, "-m", "mcem_jax.cli", "run", config, *extra,
                                   "--quiet", "--out", str(Path(tmp) / kind)],
                                  capture_output=True, text=True, env=env, cwd=ROOT)
            wall = time.perf_counter() - t
            firsts = [float(x) for x in re.findall(r"first iteration \(compile\) ([\d.]+) s",
                                                   done.stdout)]
            if done.returncode != 0 or not firsts:
                return {"error": (done.stderr.strip().splitlines() or ["?"])[-1][:200]}
            out[kind] = dict(first_iteration_s=max(firsts), variants=len(firsts), wall_s=wall)
        return out


def bench_compile(args, rec):
    """The first iteration (compile and one iteration) of every config in configs/ and of
    every method on the synthetic problem, in a fresh process with an empty compilation cache
    (cold) and again with the cache that run filled (warm); each run is one iteration of one
    seed (``--seeds 1 --set train.iterations=1``), its variants all trained; medians of
    ``--processes`` such pairs."""
    jobs = [(p.stem, str(p), []) for p in sorted((ROOT / "configs").glob("*.toml"))]
    jobs += [(f"synthetic, algo.name = {m}", str(ROOT / "configs" / "synthetic.toml"),
              ["--set", f'algo.name="{m}"'])
             for m in COMPILE_METHODS]
    if args.quick:
        jobs = jobs[:2] + jobs[-2:]
    if args.match:      # these rows again, the others kept (each remeasured row stamped)
        jobs = [j for j in jobs if args.match in j[0]]
    rows = []
    for label, config, extra in jobs:
        row, tries = dict(config=label), []
        for _ in range(args.processes):  # cold then warm, each try with a cache of its own
            one = _first_iteration_pair(config, ["--seeds", "1", "--set", "train.iterations=1",
                                                 *extra])
            if "error" in one:
                row.update(cold=None, error=one["error"])
                break
            tries.append(one)
        if tries and "error" not in row:
            med = lambda kind, k: float(np.median([t[kind][k] for t in tries]))
            for kind in ("cold", "warm"):
                row[kind] = dict(first_iteration_s=med(kind, "first_iteration_s"),
                                 wall_s=med(kind, "wall_s"), variants=tries[0][kind]["variants"],
                                 processes=len(tries))
        if args.match:
            row["commit"] = git_commit()       # rec["commit"] is the tables' header
        rows.append(row)
        print(f"compile {label}: " + ", ".join(
            f"{k} {row[k]['first_iteration_s']:.2f} s" for k in ("cold", "warm")
            if row.get(k)) + (f" ({row['error']})" if "error" in row else ""), flush=True)
    if args.match:
        new = {r["config"]: r for r in rows}
        old = rec.get("compile", [])
        rows = [new.pop(r["config"], r) for r in old] + list(new.values())
    rec["compile"] = rows


DEVICE_PROBE = """
import sys, time, jax, numpy as np
from mcem_jax.experiments.config import load_runs
from mcem_jax.training.loop import train
run = load_runs(sys.argv[1], ["algo.rollouts=2048", "train.seeds=2", "train.iterations=12",
                              "train.eval_rollouts=2"])[0]
res = train(run, progress=False)
per_it = (res["wall_s"] - res["first_iteration_s"]) / (run.iterations - 1)
print("PER_ITERATION", per_it, jax.device_count())
"""


def bench_devices(args, rec):
    rows = []
    for n in (1, 2):
        times = []
        for _ in range(3):
            out = subprocess.run([sys.executable, "-c", DEVICE_PROBE,
                                  str(ROOT / "configs" / "synthetic.toml")], capture_output=True,
                                 text=True, env={**os.environ, "JAX_NUM_CPU_DEVICES": str(n)},
                                 cwd=ROOT, check=True).stdout
            times.append(float(re.search(r"PER_ITERATION ([\d.e-]+)", out).group(1)))
        rows.append(dict(devices=n, iteration_s=float(np.median(times)), times=times))
        print(f"devices {n}: {np.median(times) * 1e3:.1f} ms per iteration (2 seeds x 2048 "
              f"rollouts, evaluation included)", flush=True)
    rec["devices"] = rows


CORES_PROBE = """
import sys, json, numpy as np, jax
sys.path.insert(0, sys.argv[1])
from bench import synthetic_update, old_update, jax_timing
from jax.sharding import Mesh, NamedSharding, PartitionSpec
sh = NamedSharding(Mesh(np.array(jax.devices()), ("rollouts",)), PartitionSpec("rollouts"))
out = {}
for m in json.loads(sys.argv[2]):
    fn, fargs, _ = synthetic_update(m, rollout_sharding=sh)
    out[f"{m}/default"] = jax_timing(fn, fargs, int(sys.argv[3]))[1]
    out[f"{m}/old"] = jax_timing(*old_update(m, rollout_sharding=sh), int(sys.argv[3]))[1]
print("RESULT", json.dumps(out), jax.device_count())
"""


def bench_cores(args, rec):
    """One update's rollouts sharded over one CPU device per core (``JAX_NUM_CPU_DEVICES``),
    per-step and blocked random numbers, beside the C reference on all cores."""
    exe = build_c()
    cores = os.cpu_count() or 1
    sizes = [1024, 4096, 16384] if not args.quick else [1024, 4096]
    out = subprocess.run([sys.executable, "-c", CORES_PROBE, str(ROOT / "scripts"),
                          json.dumps(sizes), str(args.repeats)], capture_output=True, text=True,
                         env={**os.environ, "JAX_NUM_CPU_DEVICES": str(cores)}, cwd=ROOT,
                         check=True).stdout
    got = json.loads(re.search(r"RESULT (.*) \d+$", out.strip()).group(1))
    rows = []
    for m in sizes:
        c_s = (float(np.median([c_iteration_s(exe, m, max(5, int(2000 / m) + 5), cores)
                                for _ in range(5)])) if exe else None)
        rows.append(dict(m=m, devices=cores, default_s=got[f"{m}/default"],
                         old_s=got[f"{m}/old"], c_s=c_s))
        print(f"cores m={m}: sharded over {cores} devices: default "
              f"{got[f'{m}/default'] * 1e3:.2f} ms, old default {got[f'{m}/old'] * 1e3:.2f} ms, "
              f"C {c_s and c_s * 1e3} ms", flush=True)
    rec["sharded"] = rows


@contextlib.contextmanager
def full_length_rollouts():
    """Inside: rollouts built by the engine run all ``T_max`` steps (``stop_early=False``), the
    engine before it stopped finished batches; for side-by-side timing only."""
    import mcem_jax.core.rollout as rollout_module
    import mcem_jax.methods.em as em_module
    saved = em_module.rollouts, rollout_module.rollouts
    full = functools.partial(saved[1], stop_early=False)
    em_module.rollouts = rollout_module.rollouts = full
    try:
        yield
    finally:
        em_module.rollouts, rollout_module.rollouts = saved


def bench_early(args, rec):
    """An update that stops once its batch has ended against the same update run for all
    ``T_max`` steps, side by side in rounds: MCEM with ``delta = 0.99`` at ``T_max = 1000``
    (geometric horizons, mean about 100 steps) and PoWER's first iteration on brax's
    ``inverted_pendulum`` from the zero policy (every episode falls within a few steps)."""
    cases = []
    # a fresh function object for each program: jit caches traces by function, and the two
    # must be traced apart (one inside full_length_rollouts)
    fresh = lambda f: lambda *a: f(*a)

    def compiled(f, fargs):
        t = time.perf_counter()
        out = jax.jit(fresh(f)).lower(*fargs).compile()
        return out, time.perf_counter() - t
    fn, fargs, _ = synthetic_update(50, T_max=1000)
    with full_length_rollouts():
        full, _ = compiled(fn, fargs)
    cases.append(("MCEM, delta 0.99, T_max 1000, m 50", *compiled(fn, fargs), full, fargs, 0.5))
    fn, fargs, _ = synthetic_update(50, T_max=1000, extra=("algo.narrow=true",))
    cases.append(("MCEM, delta 0.99, T_max 1000, m 50, `algo.narrow = true`",
                  *compiled(fn, fargs), full, fargs, 0.5))
    try:
        run = load_runs(ROOT / "configs" / "brax_inverted_pendulum.toml")[0]
        alg = make_em(run.env, run.policy, run.config)
        bargs = (alg.init(jnp.asarray(run.theta0, jnp.float32)), prng.key(0, run.prng),
                 jax.tree.map(jnp.asarray, run.hparams))
        with full_length_rollouts():
            bfull, _ = compiled(alg.update, bargs)
        cases.append((f"PoWER on brax inverted_pendulum from theta0, H {run.config.H}, "
                      f"m {run.config.rollouts}",
                      *compiled(alg.update, bargs), bfull, bargs, 0.2))
        nrun = load_runs(ROOT / "configs" / "brax_inverted_pendulum.toml", ["algo.narrow=true"])[0]
        nalg = make_em(nrun.env, nrun.policy, nrun.config)
        cases.append((f"PoWER on brax inverted_pendulum from theta0, H {run.config.H}, "
                      f"m {run.config.rollouts}, `algo.narrow = true`",
                      *compiled(nalg.update, bargs), bfull, bargs, 0.2))
    except Exception as e:                    # brax missing or broken: say so, measure the rest
        print(f"early: brax inverted_pendulum skipped ({type(e).__name__}: {e})", flush=True)
    rows = []
    for label, early, compile_s, full, fargs, target in cases:
        steps = int(early(*fargs)[1].env_steps)
        times = {"early": [], "full": []}
        for _ in range(args.repeats):
            for name, f in (("early", early), ("full", full)):
                t = time.perf_counter()
                jax.block_until_ready(f(*fargs))
                times[name].append(time.perf_counter() - t)
        e, f_ = float(np.median(times["early"])), float(np.median(times["full"]))
        rows.append(dict(case=label, early_s=e, full_s=f_, ratio=e / f_, target=target,
                         live_steps=steps, compile_s=compile_s))
        print(f"early: {label}: {e * 1e3:.2f} ms vs {f_ * 1e3:.2f} ms all steps "
              f"({e / f_:.2f}x; target <= {target}x)", flush=True)
    rec["early"] = rows


COLD_PROBE = """
import sys, time, json, jax, numpy as np
from mcem_jax.training import resources
from mcem_jax.experiments.config import load_runs
import mcem_jax.training.loop
tr = sys.modules["mcem_jax.training.loop"]
CLASSIC = {"xla_cpu_use_fusion_emitters": False}
out = {}

lower_checked = resources.lower_checked

def probe(jitted, args, what, lower, devices=None):
    # the training loop's program is traced and lowered here (mcem_jax.training.program._compiled), then
    # compiled by the program cache; the method's state is lowered here too, and compiled
    if not what.endswith("the update"):
        return lower_checked(jitted, args, what, lower, devices)
    t = time.perf_counter(); traced = jitted.trace(*args); out["trace_s"] = time.perf_counter() - t
    t = time.perf_counter(); lowered = traced.lower(); out["lower_s"] = time.perf_counter() - t
    one = args[:3] + (jax.numpy.int32(1),) + args[4:]
    res = {}
    for name, opts in (("fusion", {}), ("classic", CLASSIC))[::int(sys.argv[2])]:
        t = time.perf_counter(); c = lowered.compile(compiler_options=opts)
        out[f"{name}_compile_s"] = time.perf_counter() - t
        res[name] = jax.tree.leaves(jax.block_until_ready(c(*one)))
        ts = []
        for _ in range(7):
            t = time.perf_counter(); jax.block_until_ready(c(*one)); ts.append(time.perf_counter() - t)
        out[f"{name}_iteration_s"] = float(np.median(ts))
    out["identical"] = all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
                           for a, b in zip(res["fusion"], res["classic"]))
    print("RESULT", json.dumps(out), flush=True)
    sys.exit(0)

resources.lower_checked = probe
tr.train(load_runs(sys.argv[1], json.loads(sys.argv[3]))[0], progress=False)
"""

COLD_CASES = [("configs/synthetic.toml (the default run)", "synthetic.toml", []),
              ("synthetic, algo.rollouts = 4096", "synthetic.toml",
               ["algo.rollouts=4096", "train.seeds=1"]),
              ("configs/robba.toml", "robba.toml", []),
              ("configs/helicopter.toml (MCEM)", "helicopter.toml", ["train.seeds=1"])]


def bench_coldpath(args, rec):
    """Where a cold first iteration's time goes: tracing, lowering and XLA's compile of the
    training loop's program, in a fresh process with the cache off; and the same program
    compiled by XLA:CPU's classic emitters (``xla_cpu_use_fusion_emitters = False``): its
    compile time, its iteration time, and whether its numbers are bit for bit the same. Three
    fresh processes a case, the emitters' order alternating; medians."""
    rows = []
    cases = COLD_CASES[:1] if args.quick else COLD_CASES
    for label, config, sets in cases:
        runs = []
        for r in range(3):
            done = subprocess.run([sys.executable, "-c", COLD_PROBE, str(ROOT / "configs" / config),
                                   "1" if r % 2 == 0 else "-1", json.dumps(sets)],
                                  capture_output=True, text=True, cwd=ROOT,
                                  env={**os.environ, "MCEM_JAX_CACHE_DIR": "off"})
            m = re.search(r"RESULT (.*)", done.stdout)
            if done.returncode != 0 or not m:
                raise RuntimeError(f"coldpath {label}: {done.stderr.strip()[-300:]}")
            runs.append(json.loads(m.group(1)))
        row = {k: float(np.median([r[k] for r in runs])) for k in runs[0] if k != "identical"}
        row.update(case=label, identical=all(r["identical"] for r in runs))
        rows.append(row)
        print(f"coldpath {label}: trace {row['trace_s']:.2f} s, lower {row['lower_s']:.2f} s, "
              f"compile {row['fusion_compile_s']:.2f} s (classic {row['classic_compile_s']:.2f} s)"
              f", iteration {row['fusion_iteration_s'] * 1e3:.2f} ms (classic "
              f"{row['classic_iteration_s'] * 1e3:.2f} ms), identical {row['identical']}",
              flush=True)
    rec["coldpath"] = rows


RANDOMIZE_CASES = [
    # (case, config, variant, the overrides of both, the randomised run's own)
    ("helicopter, PoWER m = 100, T = 600, the 10 training winds", "helicopter.toml", "power",
     ["algo.line_search=\"off\"", "algo.elite=0"],
     [f"env.randomize.models=\"{ROOT / 'configs' / 'winds' / 'helicopter_train.csv'}\""]),
    ("helicopter, PoWER m = 100, T = 600, winds uniform", "helicopter.toml", "power",
     ["algo.line_search=\"off\"", "algo.elite=0"],
     ["env.randomize={ wind_north = { uniform = [-5.0, 5.0] }, "
      "wind_east = { uniform = [-5.0, 5.0] } }"]),
    ("synthetic, MCEM m = 1024, T = 100, noise uniform", "synthetic.toml", None,
     ["algo.rollouts=1024"], ["env.randomize.noise={ uniform = [0.0, 0.01] }"]),
]


def compiled_update(run):
    """``(compile_s, compiled, args)``: ``run``'s update compiled, at its start and key 0."""
    alg = run.method.make(run.env, run.policy, run.config)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    fargs = (state, prng.key(0, run.prng), jax.tree.map(jnp.asarray, run.hparams))
    compile_s, _, _, compiled = jax_timing(alg.update, fargs, 1)
    return compile_s, compiled, fargs


def alternate(fns, rounds: int) -> tuple[list, ...]:
    """Each of ``compiled_update``'s programs called in turn, ``rounds`` times: their times."""
    times = tuple([] for _ in fns)
    for _ in range(rounds):
        for j, (_, compiled, fargs) in enumerate(fns):
            t = time.perf_counter()
            jax.block_until_ready(compiled(*fargs))
            times[j].append(time.perf_counter() - t)
    return times


def bench_randomize(args, rec):
    """Models drawn per rollout against the nominal model: the compiled update at the same
    rollouts, timed in alternating rounds (the issue's target: at most 1.2x)."""
    rows = []
    for case, config, variant, common, drawn in RANDOMIZE_CASES:
        fns = []
        for extra in ([], drawn):
            runs = load_runs(ROOT / "configs" / config, common + extra)
            fns.append(compiled_update(next(r for r in runs if variant in (None, r.name))))
        times = alternate(fns, max(3, args.repeats))
        nominal_s, drawn_s = (float(np.median(t)) for t in times)
        ratio = float(np.median(np.array(times[1]) / np.array(times[0])))
        rows.append(dict(case=case, nominal_s=nominal_s, drawn_s=drawn_s, ratio=ratio,
                         nominal_compile_s=fns[0][0], drawn_compile_s=fns[1][0]))
        print(f"randomize {case}: nominal {nominal_s * 1e3:.1f} ms, drawn {drawn_s * 1e3:.1f} ms, "
              f"{ratio:.2f}x (compile {fns[0][0]:.1f} / {fns[1][0]:.1f} s)", flush=True)
    from mcem_jax.training.loop import train

    # a whole run (the training loop and its calm-air evaluation), after its first iteration
    case, config, variant, common, drawn = RANDOMIZE_CASES[0]
    runs = [next(r for r in load_runs(ROOT / "configs" / config, common + extra + [
        "train.iterations=10", "train.seeds=2", "train.eval_rollouts=2"]) if r.name == variant)
        for extra in ([], drawn)]
    walls = ([], [])
    for _ in range(3):
        for j, run in enumerate(runs):
            res = train(run, progress=False)
            walls[j].append(float(res["wall_s"] - res["first_iteration_s"]))
    ratio = float(np.median(np.array(walls[1]) / np.array(walls[0])))
    rows.append(dict(case=case.replace("PoWER", "PoWER run, 10 iterations x 2 seeds,"),
                     nominal_s=float(np.median(walls[0])), drawn_s=float(np.median(walls[1])),
                     ratio=ratio, nominal_compile_s=None, drawn_compile_s=None, whole_run=True))
    print(f"randomize, whole run: {ratio:.2f}x", flush=True)
    rec["randomize"] = rows


# (case, baseline's --set, with the weighting's --set): at m = 4096 on the synthetic problem
WEIGHTING_CASES = (
    ("PoWER, episode form", ["algo.name=\"power\""],
     ["algo.name=\"power\"", "algo.kl_bound=1.0"]),
    ("MCEM, step form", ["algo.name=\"mcem\""], ["algo.name=\"mcem\"", "algo.kl_bound=2.0"]),
    ("REPS against PoWER with one draw per rollout",
     ["algo.name=\"power\"", "algo.exploration=\"episode\""],
     ["algo.name=\"reps\"", "algo.covariance=\"none\""]),
)


def bench_weighting(args, rec):
    """The KL-bounded weighting's cost: the compiled update at m = 4096 with and without it,
    timed in alternating calls (the issue's target: the temperature solve at most 10% of the
    update)."""
    rows = []
    m = 4096
    for case, base, weighted in WEIGHTING_CASES:
        fns = []
        for sets in (base, weighted):
            fns.append(compiled_update(load_runs(
                ROOT / "configs" / "synthetic.toml",
                sets + [f"algo.rollouts={m}", f"algo.sigma={SIG}", f"env.noise={NOISE}",
                        f"policy.theta0={list(THETA0)}"])[0]))
        times = alternate(fns, max(5, args.repeats))
        ratio = float(np.median(np.array(times[1]) / np.array(times[0])))
        rows.append(dict(case=case, m=m, plain_s=float(np.median(times[0])),
                         weighted_s=float(np.median(times[1])), ratio=ratio,
                         plain_compile_s=fns[0][0], weighted_compile_s=fns[1][0]))
        print(f"weighting {case}: {rows[-1]['plain_s'] * 1e3:.1f} ms -> "
              f"{rows[-1]['weighted_s'] * 1e3:.1f} ms, {ratio:.2f}x", flush=True)
    # the temperature solve alone (the episode form's: 4096 scores, one channel), against the
    # plain PoWER update it is part of
    from mcem_jax.core import temperature
    s = jax.random.normal(jax.random.key(0), (m, 1), jnp.float32)
    q = jnp.ones((m, 1), jnp.float32)
    _, solve_s, _, _ = jax_timing(lambda s, q: temperature.solve_channels(s, q, 1.0), (s, q),
                                  max(7, args.repeats))
    rows.append(dict(case="the temperature solve alone (episode form)", m=m,
                     plain_s=rows[0]["plain_s"], weighted_s=rows[0]["plain_s"] + solve_s,
                     ratio=1.0 + solve_s / rows[0]["plain_s"], solve_s=solve_s,
                     plain_compile_s=rows[0]["plain_compile_s"], weighted_compile_s=None))
    print(f"weighting, the solve alone: {solve_s * 1e3:.2f} ms, "
          f"{solve_s / rows[0]['plain_s']:.1%} of PoWER's update", flush=True)
    rec["weighting"] = rows


# (case, config, variant, the overrides of both, the shared scenarios' own): per environment
# step, a run with scenarios against the same run with a model per rollout
WINDS_TRAIN = f"env.randomize.models=\"{ROOT / 'configs' / 'winds' / 'helicopter_train.csv'}\""
SCENARIO_CASES = [
    ("helicopter, PoWER m = 100, T = 600, 10 shared winds of the training 10",
     "helicopter.toml", "power", ["algo.line_search=\"off\"", "algo.elite=0", WINDS_TRAIN],
     ["env.randomize.scenarios=10"]),
    ("helicopter, PoWER as above, CVaR 30%", "helicopter.toml", "power",
     ["algo.line_search=\"off\"", "algo.elite=0", WINDS_TRAIN],
     ["env.randomize.scenarios=10", "algo.cvar=0.3"]),
    ("helicopter, CMA-ES 50 candidates, T = 600, each on 4 shared winds",
     "helicopter_generalized.toml", "cmaes_winds", [], ["env.randomize.scenarios=4"]),
    ("LQR, PoWER m = 40, T = 50, 8 scenarios, CVaR 50%", "lqr_robust.toml",
     "power_per_rollout", [], ["env.randomize.scenarios=8", "algo.cvar=0.5"]),
    ("synthetic, MCEM m = 1024, T = 100, noise uniform, 16 scenarios", "synthetic.toml", None,
     ["algo.rollouts=1024", "env.randomize.noise={ uniform = [0.0, 0.01] }"],
     ["env.randomize.scenarios=16"]),
]


def bench_scenarios(args, rec):
    """Shared scenarios against a model per rollout, per environment step: the compiled
    update timed in alternating calls, each time divided by the environment steps its metrics
    count (a black-box candidate flies ``K`` rollouts with them; the issue's target: at most
    1.1x)."""
    rows = []
    for case, config, variant, common, shared in SCENARIO_CASES:
        fns, steps = [], []
        for extra in ([], shared):
            runs = load_runs(ROOT / "configs" / config, common + extra)
            fn = compiled_update(next(r for r in runs if variant in (None, r.name)))
            steps.append(int(jax.device_get(fn[1](*fn[2])[1].env_steps)))
            fns.append(fn)
        times = alternate(fns, max(3, args.repeats))
        per = [np.array(t) / n for t, n in zip(times, steps)]
        ratio = float(np.median(per[1] / per[0]))
        rows.append(dict(case=case, per_rollout_s=float(np.median(times[0])),
                         scenarios_s=float(np.median(times[1])), per_rollout_steps=steps[0],
                         scenarios_steps=steps[1], ratio=ratio,
                         per_rollout_compile_s=fns[0][0], scenarios_compile_s=fns[1][0]))
        print(f"scenarios {case}: {rows[-1]['per_rollout_s'] * 1e3:.1f} ms ({steps[0]} steps) "
              f"-> {rows[-1]['scenarios_s'] * 1e3:.1f} ms ({steps[1]} steps), {ratio:.2f}x per "
              "step", flush=True)
    rec["scenarios"] = rows


SECTIONS = {"targets": bench_targets, "evosax": bench_evosax, "steady": bench_steady,
            "synthetic": bench_synthetic, "sharded": bench_cores,
            "profile": bench_profile, "overhead": bench_overhead, "layout": bench_layout,
            "helicopter": bench_helicopter, "robba": bench_robba, "memory": bench_memory,
            "latency": bench_latency,
            "devices": bench_devices, "early": bench_early, "compile": bench_compile,
            "coldpath": bench_coldpath, "randomize": bench_randomize,
            "scaling": bench_scaling, "gym_workers": bench_gym_workers,
            "weighting": bench_weighting, "scenarios": bench_scenarios,
            "flights": bench_flights, "flights_training": bench_flights_training,
            "flight_costs": bench_flight_costs}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def ratio_or_na(a, b) -> str:
    return f"{a / b:.2f}x" if a and b else "n/a"


def without_jax_cells(r, both_s=False) -> str:
    """A row's NumPy time, NumPy / JAX (and NumPy / ``both_s`` unless False) and Python loop /
    JAX table cells."""
    np_s, py_s = r.get("numpy_s"), r.get("python_s")
    cells = ([f"{np_s:.2f} s" if np_s >= 1 else f"{np_s * 1e3:.0f} ms", f"{np_s / r['jax_s']:.1f}x"]
             if np_s else ["n/a", "n/a"])
    if both_s is not False:
        cells.append(ratio_or_na(np_s, both_s))
    cells.append(f"{py_s / r['jax_s']:.0f}x" if py_s else "not run")
    return " | ".join(cells)


def _medians_of(rows) -> str:
    """How many fresh processes a table's medians are of (a record without the count: one)."""
    counts = sorted({r.get("processes", 1) for r in rows})
    n = "/".join(map(str, counts)) or "1"
    return f"Medians of {n} pairs of fresh processes (`--processes`), " if n != "1" else \
        "One pair of fresh processes a row, "


def section_stamp(rec, name) -> str:
    """Where a section measured with ``--only`` came from, when it differs from the header's."""
    meta = rec.get("sections", {}).get(name)
    if not meta or meta["commit"] == rec["commit"]:
        return ""
    where = f", on {meta['cpu']}" if meta.get("cpu") and meta["cpu"] != rec.get("cpu") else ""
    return (f"Measured separately: `{meta['command']}`, commit {meta['commit']}, "
            f"{meta['date']}{where}.\n")


def target_rows(rec) -> list[tuple[str, str, bool]]:
    """Each target of the project that this record measured: ``(target, result, met)``."""
    med = lambda xs: float(np.median(xs))
    rows = []
    tg = rec.get("targets")
    if tg and tg["rounds"][0].get("c_s") and "default" in tg["rounds"][0]:
        r = tg["rounds"]
        x = med([q["default"] / q["c_s"] for q in r])
        rows.append((f"default update, m = {tg['m']}: <= 1.0x the C reference on all cores",
                     f"{x:.2f}x", x <= 1.0))
        x = med([q["numpy_s"] / q["default"] for q in r])
        rows.append((f"default update, m = {tg['m']}: >= 2x faster than NumPy", f"{x:.2f}x",
                     x >= 2))
        if r[0].get("c1_small_s"):
            x = med([q["default_small"] / q["c1_small_s"] for q in r])
            rows.append((f"default update, m = {tg['small_m']}: <= 1.5x the C reference on "
                         "one thread", f"{x:.2f}x", x <= 1.5))
    for q in rec.get("steady", []):
        if q.get("c_steps_per_s"):
            x = q["steps_per_s"] / q["c_steps_per_s"]
            doubt = q.get("doubt")
            rows.append((f"`{q['case']}`, steady state: >= 50% of the C reference's steps/s",
                         f"{x:.0%}" + (f" (not judged: {doubt})" if doubt else ""),
                         None if doubt else x >= 0.5))
    for q in rec.get("early", []):
        rows.append((f"{q['case']}: the update <= {q['target']}x the full-length one",
                     f"{q['ratio']:.2f}x", q["ratio"] <= q["target"]))
    for q in rec.get("evosax", []):
        rows.append((f"default MCEM update faster than an evosax SimpleES generation, "
                     f"m = {q['m']}", f"{q['mcem_over_evosax']:.2f}x", q["mcem_over_evosax"] < 1))
    if rec.get("memory"):
        mem = rec["memory"]
        x = mem[-1]["peak_bytes"] / mem[0]["peak_bytes"] - 1
        rows.append((f"peak memory flat in T_max ({mem[0]['T_max']} to {mem[-1]['T_max']}, "
                     "at most +10%)", f"{x:+.1%}", x <= 0.10))
    for q in rec.get("randomize", []):
        rows.append((f"{q['case']}: with models drawn per rollout <= 1.2x the "
                     "nominal one", f"{q['ratio']:.2f}x", q["ratio"] <= 1.2))
    for q in rec.get("weighting", []):
        if q.get("solve_s") is not None:      # the whole weighting's rows: its own table
            rows.append((f"{q['case']}: at most 10% of PoWER's update, m = {q['m']}",
                         f"{q['ratio'] - 1:.1%}", q["ratio"] <= 1.1))
    for q in rec.get("scenarios", []):
        rows.append((f"{q['case']}: per environment step <= 1.1x a model per rollout",
                     f"{q['ratio']:.2f}x", q["ratio"] <= 1.1))
    gw = rec.get("gym_workers")
    if gw:
        rows.append((f"gymnasium {gw['env']}, 2 worker processes: >= 1.6x one process's "
                     "environment steps per second", f"{gw['ratio']:.2f}x", gw["ratio"] >= 1.6))
    for q in (rec.get("flights") or {}).get("rows", []):
        best = max(("async", "pool", "envpool2"), key=lambda b: q["ratio"][b])
        rows.append((f"{q['task']}: the fastest flights on this machine ({best}) >= 2x "
                     "gymnasium's one-process sync vector", f"{q['ratio'][best]:.2f}x",
                     q["ratio"][best] >= 2.0))
        same = max(("async", "pool"), key=lambda b: q["ratio"][b])
        rows.append((f"{q['task']}: ... with gymnasium's own simulator ({same}) >= 2x",
                     f"{q['ratio'][same]:.2f}x", q["ratio"][same] >= 2.0))
        rows.append((f"{q['task']}: Ray, 2 local actors >= 1.6x one process",
                     f"{q['ratio']['ray2']:.2f}x", q["ratio"]["ray2"] >= 1.6))
    sc = rec.get("scaling")
    if sc:
        rows_ = sc["rows"]
        top_m = max(r["m"] for r in rows_)
        at = sorted((r for r in rows_ if r["m"] == min(1024, top_m)), key=lambda r: r["d"])
        if len(at) >= 2:
            a, b = at[-2], at[-1]
            x = (b["update_s"] / a["update_s"]) / (b["d"] / a["d"])
            rows.append((f"the update at d = {b['d']}, m = {b['m']}: time grows at most "
                         f"linearly in d (time ratio / d ratio from d = {a['d']})", f"{x:.2f}",
                         x <= 1.0))
    lat = rec.get("latency")
    if lat:
        rows.append(("`mcem-jax run configs/synthetic.toml`, cold: first iteration < 2 s",
                     f"{lat['cold']['first_iteration_s']:.2f} s",
                     lat["cold"]["first_iteration_s"] < 2))
        rows.append(("... warm (the caches the cold run filled): first iteration < 0.5 s",
                     f"{lat['warm']['first_iteration_s']:.2f} s",
                     lat["warm"]["first_iteration_s"] < 0.5))
        rows.append(("... its whole wall time, cold (`time mcem-jax run configs/synthetic.toml`; "
                     "no target)", f"{lat['cold']['wall_s']:.2f} s", None))
    return rows


def tables(rec) -> str:
    out = [f"Machine: {rec['cpu']}, {rec['cores']} cores; {rec['machine']}; numpy "
           f"{np.__version__}; gcc {rec['gcc']}. Date {rec['date']}, commit {rec['commit']}.",
           f"Command: `{rec['command']}`. Medians of {rec['repeats']} calls after a warm-up.", ""]
    targets = target_rows(rec)
    if targets:
        out += ["### The targets", "", "Each read off the tables below.", "",
                "| target | measured | met? |", "|---|---|---|"]
        out += [f"| {t} | {v} | {'-' if ok is None else 'yes' if ok else '**missed**'} |"
                for t, v, ok in targets]
        out.append("")
    if "targets" in rec and rec["targets"]["rounds"][0]["c_s"]:
        tg = rec["targets"]
        rows = tg["rounds"]

        def spread(vals, fmt):
            return (f"{fmt.format(np.median(vals))} ({fmt.format(min(vals))}-"
                    f"{fmt.format(max(vals))})")

        out += [f"### The speed targets, in {len(rows)} rounds (one JAX CPU device)", "",
                section_stamp(rec, "targets"),
                "Each round: the update's median of the calls, the C program, NumPy, back to "
                "back. Median over rounds (range).", "",
                f"| m = {tg['m']} | update | / C on {tg['threads']} threads (target <= 1.0x) | "
                "NumPy / it (target >= 2x) |", "|---|---|---|---|"]
        for name, label in (("default", "the default"), ("old", OLD_LABEL),
                            ("floor", "not the engine: the same work hand-fused in JAX")):
            if name not in rows[0]:
                continue
            out.append(f"| {label} | {spread([r[name] * 1e3 for r in rows], '{:.2f}')} ms | "
                       f"{spread([r[name] / r['c_s'] for r in rows], '{:.2f}')}x | "
                       f"{spread([r['numpy_s'] / r[name] for r in rows], '{:.2f}')}x |")
        out += [f"| C reference | {spread([r['c_s'] * 1e3 for r in rows], '{:.2f}')} ms | | |",
                f"| NumPy | {spread([r['numpy_s'] * 1e3 for r in rows], '{:.2f}')} ms | | |", ""]
        if "default_small" in rows[0] and rows[0].get("c1_small_s"):
            out += [f"| m = {tg['small_m']} | update | / C on 1 thread (target <= 1.5x) |",
                    "|---|---|---|",
                    f"| the default | {spread([r['default_small'] * 1e3 for r in rows], '{:.3f}')}"
                    f" ms | {spread([r['default_small'] / r['c1_small_s'] for r in rows], '{:.2f}')}x |",
                    f"| C reference, 1 thread | "
                    f"{spread([r['c1_small_s'] * 1e3 for r in rows], '{:.3f}')} ms | |", ""]
    if "evosax" in rec:
        out += ["### Against evosax: one generation of the same rollouts (T = 100), 3 rounds", "",
                section_stamp(rec, "evosax"),
                "evosax's SimpleES with CEM's settings (`algo.name = \"evosax:SimpleES\"`): ask, "
                "one 100-step rollout per candidate without exploration, tell. CEM: the "
                "project's, on the same rollouts. MCEM: the default update (per-step "
                "exploration). Medians over rounds.", "",
                "| m | evosax SimpleES | CEM | MCEM | MCEM / evosax (target < 1) |",
                "|---|---|---|---|---|"]
        for r in rec["evosax"]:
            out.append(f"| {r['m']} | {r['evosax:SimpleES_s'] * 1e3:.2f} ms | "
                       f"{r['cem_s'] * 1e3:.2f} ms | {r['mcem_s'] * 1e3:.2f} ms | "
                       f"{r['mcem_over_evosax']:.2f}x |")
        out.append("")
    if "steady" in rec:
        out += ["### The commands in steady state: environment steps per second", "",
                section_stamp(rec, "steady"),
                "By difference of a run of N and of 4N iterations (fixed costs cancel), the "
                "median of interleaved pairs with their spread; a rate whose pairs disagree or "
                "that beats C on every core is marked, not judged; "
                "exploring, evaluation and line-search steps counted. A run trains its "
                "variants one by one (as `mcem-jax run` does), a sweep its points as the fewest "
                "programs. C: the reference on a batch of the same number of rollouts (seeds x "
                "rollouts), all cores; it exists for the synthetic problem only.", "",
                "| command | runs (programs) | N, 4N | steps/s | C steps/s | / C (target >= 50%) |",
                "|---|---|---|---|---|---|"]
        for r in rec["steady"]:
            frac = (f"{r['steps_per_s'] / r['c_steps_per_s']:.0%}" if r.get("c_steps_per_s")
                    else "n/a")
            if r.get("doubt"):
                frac += f" (not judged: {r['doubt']})"
            if r.get("pair_steps_per_s"):
                frac += (f"; pairs {min(r['pair_steps_per_s']):.3g}.."
                         f"{max(r['pair_steps_per_s']):.3g}")
            c = f"{r['c_steps_per_s']:.3g}" if r.get("c_steps_per_s") else "n/a"
            at = (f" (commit {r['commit']})" if r.get("commit") and r["commit"] != rec["commit"]
                  else "")
            out.append(f"| `{r['case']}`{at} | {r['runs']} ({r['programs']}) | "
                       f"{r['iterations'][0]}, {r['iterations'][1]} | "
                       f"{r['steps_per_s']:.3g} | {c} | {frac} |")
        out.append("")
    if "synthetic" in rec:
        out += ["### Synthetic problem, one MCEM update (T_max = 100)", "",
                section_stamp(rec, "synthetic"),
                "| m | default | steps/s | compile | old default | old / default | NumPy / default | "
                f"Python loop / default | C ({rec['cores']} threads) | default / C | C 1 thread |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rec["synthetic"]:
            c = f"{r['c_s'] * 1e3:.2f} ms" if r["c_s"] else "n/a"
            c1 = f"{r['c1_s'] * 1e3:.2f} ms" if r["c1_s"] else "n/a"
            py = f"{r['python_s'] / r['jax_s']:.0f}x" if r["python_s"] else "not run"
            out.append(f"| {r['m']} | {r['jax_s'] * 1e3:.2f} ms | {r['jax_steps_per_s']:.3g} | "
                       f"{r['compile_s']:.2f} s | {r['jax_old_s'] * 1e3:.2f} ms | "
                       f"{r['jax_old_s'] / r['jax_s']:.2f}x | {r['numpy_s'] / r['jax_s']:.2f}x | "
                       f"{py} | {c} | {ratio_or_na(r['jax_s'], r['c_s'])} | {c1} |")
        out.append("")
    if "sharded" in rec:
        out += ["### One update's rollouts sharded over one CPU device per core", "",
                section_stamp(rec, "sharded"),
                "| m | devices | default | old default | C, all cores | default / C | "
                "NumPy / default |", "|---|---|---|---|---|---|---|"]
        numpy = {r["m"]: r["numpy_s"] for r in rec.get("synthetic", [])}
        for r in rec["sharded"]:
            ratio = f"{r['default_s'] / r['c_s']:.2f}x" if r["c_s"] else "n/a"
            c = f"{r['c_s'] * 1e3:.2f} ms" if r["c_s"] else "n/a"
            vs_np = f"{numpy[r['m']] / r['default_s']:.2f}x" if r["m"] in numpy else "n/a"
            out.append(f"| {r['m']} | {r['devices']} | {r['default_s'] * 1e3:.2f} ms | "
                       f"{r['old_s'] * 1e3:.2f} ms | {c} | {ratio} | {vs_np} |")
        out.append("")
    if "profile" in rec:
        p = rec["profile"]
        out += [f"### Where the update's time goes (m = {p['m']}, T = {p['T']})", "",
                "| part | time | share of the update |", "|---|---|---|"]
        for name, key in [("whole update", "update_s"), ("rollouts only (no M-step)", "rollouts_s"),
                          ("per-step random numbers of the default generator alone (fold_in, "
                           "split, 2 normal draws per step)", "random_s"),
                          ("dynamics + policy + E-step, random numbers given", "dynamics_given_noise_s"),
                          ("the same m x T x 4 values as one flat threefry `bits` call", "flat_bits_s"),
                          ("... as one flat `normal` call (bits + erfinv)", "flat_normal_s"),
                          ("... as a murmur3-finaliser counter hash (bits only)", "hash_bits_s")]:
            out.append(f"| {name} | {p[key] * 1e3:.2f} ms | {p[key] / p['update_s']:.0%} |")
        out.append("")
    if "overhead" in rec:
        o = rec["overhead"]
        out += ["### The cost of a step whatever the batch (the default update, T = 100)", "",
                section_stamp(rec, "overhead"),
                f"A step costs at least a = {o['fixed_per_step_s'] * 1e6:.2f} us (the smallest "
                f"batch), and b = {o['per_rollout_step_s'] * 1e9:.2f} ns more per rollout-step "
                "(the largest two). Kernels a step: what one block of the rollout loop runs (its "
                "draws and its steps) over its steps (`scripts/hlo_kernels.py`).", "",
                "| m | update | per step | kernels a step |", "|---|---|---|---|"]
        for r in o["rows"]:
            k = r.get("kernels_per_step")
            out.append(f"| {r['m']} | {r['update_s'] * 1e3:.3f} ms | "
                       f"{r['update_s'] / o['T'] * 1e6:.2f} us | "
                       f"{'n/a' if k is None else f'{k:.1f}'} |")
        out.append("")
        if o.get("envs"):
            m = o["envs"][0]["m"]
            out += [f"Every built-in environment that runs in JAX: a plain MCEM update (per-step "
                    f"exploration; no line search, elite or reuse) of {m} rollouts, run for all "
                    "`T_max` steps. Steps an iteration: the environment's `Env.unroll` at this "
                    "batch (`rollout.steps_per_iteration`).", "",
                    "| environment | config | T_max | steps an iteration | kernels a step | "
                    "update | per step |", "|---|---|---|---|---|---|---|"]
            for r in o["envs"]:
                out.append(f"| {r['env']} | {r['config']} | {r['T_max']} | {r['unroll']} | "
                           f"{r['kernels_per_step']:.1f} | {r['update_s'] * 1e3:.2f} ms | "
                           f"{r['update_s'] / r['T_max'] * 1e6:.1f} us |")
            out.append("")
    if "layout" in rec:
        out += ["### Rollouts first or last in a step's arrays (`algo.rollout_axis`), 3 rounds",
                "", "| problem | m | random numbers | `\"first\"` (default) | `\"last\"` | "
                "last / first (median of rounds) |", "|---|---|---|---|---|---|"]
        for r in rec["layout"]:
            rnd = ("threefry, per step" if r["random"] == "default"
                   else "`prng=hash`, `rng_block=50`")
            out.append(f"| {r['env']} | {r['m']} | {rnd} | {r['first_s'] * 1e3:.2f} ms | "
                       f"{r['last_s'] * 1e3:.2f} ms | {r['last_over_first']:.2f}x |")
        out.append("")
    if "helicopter" in rec:
        out += ["### Helicopter, one MCEM update (T_max = 600, per-step exploration)", "",
                section_stamp(rec, "helicopter"),
                "NumPy and the Python loop: `scripts/reference/numpy_helicopter.py` (float64), the same "
                "rollouts, channels and E-step.", "",
                "| m | default | steps/s | compile | old default | NumPy | NumPy / default | "
                "Python loop / default |", "|---|---|---|---|---|---|---|---|"]
        for r in rec["helicopter"]:
            old = r.get("jax_old_s")
            old_txt = f"{old * 1e3:.1f} ms ({old / r['jax_s']:.2f}x)" if old else "n/a"
            out.append(f"| {r['m']} | {r['jax_s'] * 1e3:.1f} ms | {r['jax_steps_per_s']:.3g} | "
                       f"{r['compile_s']:.2f} s | {old_txt} | {without_jax_cells(r)} |")
        out.append("")
    if "robba" in rec:
        out += ["### RobBa, one MCEM update with reuse (T_max = 200)", "",
                "NumPy and the Python loop: `scripts/reference/numpy_robba.py` (float64), the analytic "
                "model's rollouts and E-step without the reuse.", "",
                "| model | m | update | steps/s | compile | NumPy | NumPy / JAX | "
                "Python loop / JAX |", "|---|---|---|---|---|---|---|---|"]
        for r in rec["robba"]:
            out.append(f"| {r['env']} | {r['m']} | {r['jax_s'] * 1e3:.1f} ms | "
                       f"{r['jax_steps_per_s']:.3g} | {r['compile_s']:.2f} s | "
                       f"{without_jax_cells(r)} |")
        out.append("")
    if "memory" in rec:
        base = rec["memory"][0]["peak_bytes"]
        out += ["### Peak memory of one update (m = 1024, XLA memory analysis)", "",
                "| T_max | default: peak | temporaries | vs T_max = 100 | `rng_block=0`: peak | vs T_max = 100 |",
                "|---|---|---|---|---|---|"]
        base_b = rec["memory"][0].get("block_peak_bytes")
        for r in rec["memory"]:
            b = r.get("block_peak_bytes")
            blk = (f"{b / 2 ** 20:.3f} MiB | {b / base_b - 1:+.1%}" if b and base_b
                   else "n/a | n/a")
            out.append(f"| {r['T_max']} | {r['peak_bytes'] / 2 ** 20:.3f} MiB | "
                       f"{r['temp_bytes'] / 2 ** 20:.3f} MiB | {r['peak_bytes'] / base - 1:+.1%} | "
                       f"{blk} |")
        out.append("")
    if "latency" in rec:
        out += ["### First call of `mcem-jax run configs/synthetic.toml` (a fresh process)", "",
                section_stamp(rec, "latency"),
                _medians_of(rec["latency"].values()) + "each pair with a cache of its own, "
                "cold then warm. Warm: the compilation cache and the program cache "
                "(`mcem_jax/training/cache.py`: the training loop's compiled program, loaded without "
                "tracing) that the cold run filled.", "",
                "| caches | wall | first iteration (compile + 1 step) |",
                "|---|---|---|"]
        for label, r in rec["latency"].items():
            out.append(f"| {label} | {r['wall_s']:.2f} s | {r['first_iteration_s']:.2f} s |")
        out.append("")
    if "gym_workers" in rec:
        gw = rec["gym_workers"]
        out += ["### gymnasium rollouts over worker processes (`env.workers`)", "",
                section_stamp(rec, "gym_workers"),
                f"{gw['env']}, {gw['m']} rollouts x {gw['T']} steps of a linear policy, one "
                "process against two worker processes (the same numbers, bit for bit), "
                "alternating, 3 rounds.", "",
                "| one process | 2 workers | ratio (median of the rounds') |", "|---|---|---|",
                f"| {np.median(gw['serial']):.0f} steps/s | {np.median(gw['workers2']):.0f} "
                f"steps/s | {gw['ratio']:.2f}x |", ""]
    if "flights" in rec:
        fl = rec["flights"]
        names = {"sync": "gymnasium sync, 1 process", "async": "gymnasium AsyncVectorEnv "
                 "(a process a copy)", "pool": "`flights.workers = 2` (gymnasium)",
                 "envpool1": "`envpool:`, 1 thread", "envpool2": "`envpool:`, 2 threads",
                 "ray2": "Ray, 2 local actors (gymnasium)"}
        out += ["### Flights outside JAX (`[flights]`, `envpool:`)", "",
                section_stamp(rec, "flights"),
                f"{fl['rows'][0]['m']} rollouts of up to {fl['rows'][0]['T']} steps of a linear "
                "policy (parameters 0.1 N(0, 1)), flown by the engine's flyer (the policy "
                "called on every copy at once), each backend in turn, "
                f"{fl['rounds']} rounds: environment steps per second (median) and the ratio "
                "to gymnasium's sync vector (median of the rounds' ratios). Every gymnasium "
                "backend flies the same numbers (tests/test_flights.py); EnvPool's tasks are "
                "its own C++ ports, another simulator.", "",
                "| backend | " + " | ".join(q["task"] for q in fl["rows"]) + " |",
                "|---|" + "---|" * len(fl["rows"])]
        for b, label in names.items():
            out.append(f"| {label} | " + " | ".join(
                f"{q['median'][b]:.0f} ({q['ratio'][b]:.2f}x)" for q in fl["rows"]) + " |")
        out += ["", "How far EnvPool's ports are from gymnasium's simulators: the returns of "
                "the same controllers (the rows above, each from its own seeded start; EnvPool "
                "draws its starts with its own generator, so a row's two returns differ by "
                "the start too), and the difference of the means in standard errors (z; "
                "|z| < 2: no difference this sample can see). Every gymnasium backend's "
                "returns equal the sync vector's, EnvPool's 2 threads its 1 thread's, as "
                "marked.", "",
                "| task | gymnasium (mean +- sd) | EnvPool (mean +- sd) | z | gymnasium "
                "backends equal | EnvPool threads equal |", "|---|---|---|---|---|---|"]
        for q in fl["rows"]:
            g, e = q["gym_return"], q["envpool_return"]
            out.append(f"| {q['task']} | {g[0]:.1f} +- {g[1]:.1f} | {e[0]:.1f} +- {e[1]:.1f} | "
                       f"{q['z']:+.2f} | {'yes' if q['gym_same'] else '**no**'} | "
                       f"{'yes' if q['pool_same'] else '**no**'} |")
        out += ["", "Ray's overhead a plan (a 1-step plan on 2 actors less one on one process), "
                "and from it an **estimate**, not a measurement: steps/s of a plan of one "
                "1000-step rollout an actor on 16 and 64 actors of one process's rate "
                "(`mcem_jax.training.flights.estimate`; it assumes the overhead does not grow "
                "with the actors).", "",
                "| task | overhead a plan | estimate, 16 actors | estimate, 64 actors |",
                "|---|---|---|---|"]
        for q in fl["rows"]:
            out.append(f"| {q['task']} | {q['ray_overhead_s'] * 1e3:.1f} ms | "
                       f"{q['estimate']['16']:.0f} steps/s | {q['estimate']['64']:.0f} "
                       "steps/s |")
        out.append("")
    if "flight_costs" in rec:
        fc = rec["flight_costs"]
        med, us = fc["median"], lambda r: 1e6 / r
        out += [f"### Where a step flown outside JAX goes ({fc['task']})", "",
                section_stamp(rec, "flight_costs"),
                f"{fc['m']} rollouts of {fc['T']} steps in gymnasium's sync vector, one process "
                "(`bench_flight_costs`): each policy flown by the engine's flyer at parameters "
                "0.1 N(0, 1), then the actions it sent replayed with no policy call (the "
                "simulator alone), and a bang-bang gait replayed the same way; "
                f"{fc['rounds']} alternating rounds, medians.", "",
                "| flown | steps/s | microseconds a step | the policy's share a step |",
                "|---|---|---|---|"]
        for k, label in (("linear", "linear policy"), ("mlp", "MLP (16 tanh)")):
            out.append(f"| {label}, flyer | {med[k]:.0f} | {us(med[k]):.0f} | "
                       f"{fc['policy_us'][k]:.0f} us |")
            out.append(f"| {label}'s actions, replayed | {med[k + '_replay']:.0f} | "
                       f"{us(med[k + '_replay']):.0f} | - |")
        out += [f"| bang-bang gait, replayed | {med['gait_replay']:.0f} | "
                f"{us(med['gait_replay']):.0f} | - |", ""]
    if "flights_training" in rec:
        ft = rec["flights_training"]
        one = ft["rows"][0]["steps_per_s"]
        out += [f"### Training on {ft['task']} on each flights backend", "",
                section_stamp(rec, "flights_training"),
                "configs/locomotion.toml's PoWER (16 rollouts of 1000 steps, 1 seed), trained "
                "as `mcem-jax run` trains it: environment steps per second of the whole "
                "training in steady state (6 iterations against 2; exploring and evaluation "
                "steps), so the method's own compute and the evaluations are in it.", "",
                "| flights | steps/s | against one process |", "|---|---|---|"]
        for r in ft["rows"]:
            out.append(f"| {r['backend']} | {r['steps_per_s']:.0f} | "
                       f"{r['steps_per_s'] / one:.2f}x |")
        out.append("")
    if "scaling" in rec:
        sc = rec["scaling"]
        ds = sorted({r["d"] for r in sc["rows"]})
        ms = sorted({r["m"] for r in sc["rows"]})
        cell = {(r["d"], r["m"]): r for r in sc["rows"]}
        out += [f"### The update against the number of parameters ({sc['device']})", "",
                section_stamp(rec, "scaling"),
                "MCEM with exploration per step, 100 steps of the synthetic problem, an `mlp` "
                "policy of one hidden layer (`d = 4 h + 1` parameters). Each cell: the update's "
                "median time, its peak memory (XLA's buffers) and compile time. A GPU table "
                "needs a GPU: not measured here.", "",
                "| d | " + " | ".join(f"m = {m}" for m in ms) + " |",
                "|---|" + "---|" * len(ms)]
        for d in ds:
            out.append(f"| {d} | " + " | ".join(
                f"{cell[d, m]['update_s'] * 1e3:.1f} ms, {cell[d, m]['peak_bytes'] / 2 ** 20:.1f} "
                f"MiB, {cell[d, m]['compile_s']:.1f} s" if (d, m) in cell else "" for m in ms)
                + " |")
        out.append("")
        chunked = [r for r in sc["rows"] if r.get("chunk")]
        if chunked:
            out += ["Where the engine flies the rollouts in chunks (on a CPU, batches of at "
                    "most 2^19 / d rollouts one after another, `rollout.auto_chunk`), the same "
                    "update as one batch (`algo.chunk = 0`) beside, up to m d = 2^24. The same "
                    "numbers to float rounding (tests/test_chunk.py).", "",
                    "| d | m | chunk | update | one batch | one batch / chunked | compile | "
                    "compile, one batch | memory | memory, one batch |",
                    "|---|---|---|---|---|---|---|---|---|---|"]
            for r in chunked:
                o = r.get("one_batch")
                out.append(
                    f"| {r['d']} | {r['m']} | {r['chunk']} | {r['update_s'] * 1e3:.1f} ms | "
                    + (f"{o['update_s'] * 1e3:.1f} ms | {o['update_s'] / r['update_s']:.2f}x | "
                       if o else "not measured | | ")
                    + f"{r['compile_s']:.1f} s | " + (f"{o['compile_s']:.1f} s | " if o else "| ")
                    + f"{r['peak_bytes'] / 2 ** 20:.1f} MiB | "
                    + (f"{o['peak_bytes'] / 2 ** 20:.1f} MiB |" if o else " |"))
            out.append("")
    if "randomize" in rec:
        out += ["### Models drawn per rollout (`[env.randomize]`) against the nominal model",
                "", section_stamp(rec, "randomize"),
                "The compiled update at the same rollouts, nominal and randomised timed in "
                "alternating calls, and a whole training run in alternating runs (3); the ratio "
                "is the median of the pairs' ratios.", "",
                "| case | nominal | drawn | ratio | compile, nominal / drawn |",
                "|---|---|---|---|---|"]
        for r in rec["randomize"]:
            compile_cell = ("(its first iteration left out)" if r.get("whole_run") else
                            f"{r['nominal_compile_s']:.1f} / {r['drawn_compile_s']:.1f} s")
            out.append(f"| {r['case']} | {r['nominal_s'] * 1e3:.1f} ms | "
                       f"{r['drawn_s'] * 1e3:.1f} ms | {r['ratio']:.2f}x | {compile_cell} |")
        out.append("")
    if "weighting" in rec:
        out += ["### The KL-bounded weighting (`algo.kl_bound`) against the rewards as given",
                "", section_stamp(rec, "weighting"),
                "One compiled update on the synthetic problem, with and without the weighting, "
                "timed in alternating calls; the ratio is the median of the pairs' ratios.", "",
                "| case | m | without | with | ratio | compile, without / with |",
                "|---|---|---|---|---|---|"]
        for r in rec["weighting"]:
            if r.get("solve_s") is not None:
                out.append(f"| {r['case']}, beside PoWER's update | {r['m']} | "
                           f"{r['plain_s'] * 1e3:.1f} ms | + {r['solve_s'] * 1e3:.2f} ms | "
                           f"{r['ratio']:.2f}x | |")
                continue
            out.append(f"| {r['case']} | {r['m']} | {r['plain_s'] * 1e3:.1f} ms | "
                       f"{r['weighted_s'] * 1e3:.1f} ms | {r['ratio']:.2f}x | "
                       f"{r['plain_compile_s']:.1f} / {r['weighted_compile_s']:.1f} s |")
        out.append("")
    if "scenarios" in rec:
        out += ["### Shared scenarios (`env.randomize.scenarios`) against a model per rollout",
                "", section_stamp(rec, "scenarios"),
                "One compiled update each, timed in alternating calls; each time is divided by "
                "the environment steps the update's metrics count (a CMA-ES candidate flies its "
                "4 winds), and the ratio is the median of the pairs' ratios per step.", "",
                "| case | a model per rollout | scenarios | ratio per step | compile, "
                "without / with |", "|---|---|---|---|---|"]
        for r in rec["scenarios"]:
            out.append(f"| {r['case']} | {r['per_rollout_s'] * 1e3:.1f} ms "
                       f"({r['per_rollout_steps']} steps) | {r['scenarios_s'] * 1e3:.1f} ms "
                       f"({r['scenarios_steps']} steps) | {r['ratio']:.2f}x | "
                       f"{r['per_rollout_compile_s']:.1f} / {r['scenarios_compile_s']:.1f} s |")
        out.append("")
    if "early" in rec:
        out += ["### No steps for finished episodes (an update against the same update run for "
                "all T_max steps)", "", section_stamp(rec, "early"),
                "`algo.narrow = true`: once at most a quarter of the rollouts are live, they go "
                "on in a narrower batch (a second loop in the program: its compile time beside).",
                "", "| update | stopping early | all steps | ratio (target) | live steps | "
                "compile |", "|---|---|---|---|---|---|"]
        for r in rec["early"]:
            c = f"{r['compile_s']:.2f} s" if r.get("compile_s") is not None else "n/a"
            out.append(f"| {r['case']} | {r['early_s'] * 1e3:.2f} ms | {r['full_s'] * 1e3:.2f} ms "
                       f"| {r['ratio']:.2f}x (<= {r['target']}x) | {r['live_steps']} | {c} |")
        out.append("")
    if "compile" in rec:
        out += ["### First iteration of every config and method (compile + one iteration, a "
                "fresh process)", "", section_stamp(rec, "compile"),
                "Cold: empty caches; warm: the compilation and program caches the cold run "
                "filled (a program that calls LAPACK is not kept: it starts as before, from "
                "tracing; rows measured before cd93ee0 kept no program whose compile was a "
                "compilation-cache hit of another variant's either). "
                "The slowest variant of a config is shown. "
                + _medians_of(r["cold"] for r in rec["compile"] if r.get("cold")) + "each "
                "pair with a cache of its own.", "",
                "| config | variants | cold | warm | cold wall (process) |", "|---|---|---|---|---|"]
        for r in rec["compile"]:
            if not r.get("cold"):
                out.append(f"| {r['config']} | | failed: {r.get('error', '')} | | |")
                continue
            warm = f"{r['warm']['first_iteration_s']:.2f} s" if r.get("warm") else "-"
            label = r["config"] + (f" (remeasured at {r['commit']})" if r.get("commit") else "")
            out.append(f"| {label} | {r['cold']['variants']} | "
                       f"{r['cold']['first_iteration_s']:.2f} s | {warm} | "
                       f"{r['cold']['wall_s']:.1f} s |")
        out.append("")
    if "coldpath" in rec:
        out += ["### Where a cold first iteration goes (the training loop's program, a fresh "
                "process, no cache)", "", section_stamp(rec, "coldpath"),
                "Tracing and lowering are Python; compile is XLA's, with its default fusion "
                "emitters and with its classic emitters (`xla_cpu_use_fusion_emitters = "
                "False`); one iteration of the same program compiled each way; whether the "
                "two give the same numbers bit for bit. Medians of 3 fresh processes.", "",
                "| program of | trace | lower | compile | compile, classic | iteration | "
                "iteration, classic | same numbers |", "|---|---|---|---|---|---|---|---|"]
        for r in rec["coldpath"]:
            out.append(f"| {r['case']} | {r['trace_s']:.2f} s | {r['lower_s']:.2f} s | "
                       f"{r['fusion_compile_s']:.2f} s | {r['classic_compile_s']:.2f} s | "
                       f"{r['fusion_iteration_s'] * 1e3:.2f} ms | "
                       f"{r['classic_iteration_s'] * 1e3:.2f} ms | "
                       f"{'yes' if r['identical'] else 'no'} |")
        out.append("")
    if "devices" in rec:
        one = rec["devices"][0]["iteration_s"]
        out += ["### Seeds sharded over CPU devices (2 seeds x 2048 rollouts per iteration)", "",
                "| devices | per iteration | vs 1 device |", "|---|---|---|"]
        for r in rec["devices"]:
            out.append(f"| {r['devices']} | {r['iteration_s'] * 1e3:.1f} ms | "
                       f"{one / r['iteration_s']:.2f}x faster |")
        out.append("")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--processes", type=int, default=3,
                    help="latency, compile: fresh processes a row (its medians)")
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke test)")
    ap.add_argument("--only", nargs="*", choices=list(SECTIONS), help="these sections only")
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench_results"))
    ap.add_argument("--match", help="compile, steady: only the rows (configs and methods, "
                                    "commands) whose label contains this, the others kept")
    args = ap.parse_args()
    if args.processes < 1:
        ap.error(f"--processes must be >= 1 (the fresh processes a row's medians are of), got "
                 f"{args.processes}")
    if args.match and (not args.only or len(args.only) != 1
                       or args.only[0] not in ("compile", "steady")):
        ap.error("--match remeasures rows of one table: use it with --only compile or "
                 "--only steady")
    gcc = subprocess.run(["gcc", "-dumpfullversion"], capture_output=True, text=True).stdout.strip()
    rec = dict(commit=git_commit(), machine=machine(), cpu=cpu_name(), cores=os.cpu_count(),
               gcc=gcc or "absent", date=time.strftime("%Y-%m-%d"), repeats=args.repeats,
               command="python scripts/bench.py " + " ".join(sys.argv[1:]))
    if args.only and Path(args.out + ".json").is_file():
        # some sections only: keep the others' measurements, and stamp these with their own
        # commit and command (nothing measured before is lost)
        old = json.loads(Path(args.out + ".json").read_text())
        stamp = {k: rec[k] for k in ("commit", "date", "command", "cpu")}
        # (a --match run stamps its rows, not the table)
        rec = {**old, "sections": {**old.get("sections", {}),
                                   **{name: stamp for name in args.only
                                      if not args.match}}}
    for name in args.only or SECTIONS:
        SECTIONS[name](args, rec)
    with atomic(args.out + ".json") as f:
        json.dump(rec, f, indent=1)
    with atomic(args.out + ".md") as f:
        f.write(tables(rec) + "\n")
    print(tables(rec))
    print(f"wrote {args.out}.json, {args.out}.md")


if __name__ == "__main__":
    main()
