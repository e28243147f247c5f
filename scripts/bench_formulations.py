"""Formulations of the rollout loop, each measured against the engine's own on the same
programs: kernels a rollout step runs (``scripts/hlo_kernels.py``), time per call, compile time,
and whether the numbers are the engine's bit for bit. Writes ``docs/formulations.{json,md}``.

    python scripts/bench_formulations.py [--rounds 7] [--repeats 5] [--quick] [--page-only]

Each program is compiled once per formulation; then, in rounds, every formulation's program is
called ``--repeats`` times back to back (medians, ``block_until_ready`` per call), so the
ratios of a round share one load; the page gives the median over rounds. The formulations:

- the engine's own (each environment's ``Env.unroll``);
- ``unroll`` 1, 2 and 5: steps per iteration of the rollout loop (``lax.scan``'s ``unroll``);
- the loop carry packed into one array per dtype (one concatenation a step, in the hope of one
  kernel writing the whole carry);
- settings: the rollouts last in a step's arrays, blocks of 25 and of 100 steps (another
  random stream, so other numbers by design);
- XLA:CPU's classic emitters (a compile option: ``xla_cpu_use_fusion_emitters = False``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import hlo_kernels  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from provenance import git_commit, machine  # noqa: E402

from mcem_jax.core import prng  # noqa: E402
from mcem_jax.core.rollout import steps_per_iteration  # noqa: E402
from mcem_jax.experiments.config import load_runs  # noqa: E402

OUT = ROOT / "docs" / "formulations"


# --- formulations --------------------------------------------------------------------------

def _pack(tree):
    """The numeric leaves of ``tree`` raveled and concatenated, one array per dtype (PRNG keys
    left as they are), and what rebuilds the tree."""
    leaves, treedef = jax.tree.flatten(tree)
    groups: dict[str, list[int]] = {}
    for i, x in enumerate(leaves):
        if not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            groups.setdefault(jnp.dtype(x.dtype).name, []).append(i)
    packed = {k: jnp.concatenate([jnp.ravel(leaves[i]) for i in idx]) for k, idx in groups.items()}
    numeric = {i for idx in groups.values() for i in idx}
    keys = [None if i in numeric else x for i, x in enumerate(leaves)]
    shapes = [getattr(x, "shape", ()) for x in leaves]
    return (packed, keys), (treedef, tuple((k, tuple(v)) for k, v in groups.items()), shapes)


def _unpack(packed_keys, how):
    packed, keys = packed_keys
    treedef, groups, shapes = how
    leaves = list(keys)
    for k, idx in groups:
        off = 0
        for i in idx:
            size = int(np.prod(shapes[i], dtype=int))
            leaves[i] = packed[k][off:off + size].reshape(shapes[i])
            off += size
    return jax.tree.unflatten(treedef, leaves)


@contextlib.contextmanager
def packed_carry():
    """Every ``lax.scan`` of :mod:`mcem_jax.core.rollout` traced with its carry packed (its body
    unpacks the carry, takes the step, packs it again)."""
    import mcem_jax.core.rollout as rollout_module
    real = rollout_module.jax

    def scan(f, init, xs=None, length=None, **kw):
        packed, how = _pack(init)

        def body(c, x):
            c, y = f(_unpack(c, how), x)
            return _pack(c)[0], y
        c, ys = real.lax.scan(body, packed, xs, length=length, **kw)
        return _unpack(c, how), ys

    class Through:
        def __init__(self, inner, **own):
            self._inner, self._own = inner, own

        def __getattr__(self, name):
            return self._own[name] if name in self._own else getattr(self._inner, name)

    rollout_module.jax = Through(real, lax=Through(real.lax, scan=scan))
    try:
        yield
    finally:
        rollout_module.jax = real


@dataclasses.dataclass(frozen=True)
class Formulation:
    label: str
    unroll: int | None = None              # Env.unroll (None: the environment's own)
    sets: tuple[str, ...] = ()             # config settings
    patch: object = None                   # a context manager, around tracing
    options: dict | None = None            # XLA compile options
    same_stream: bool = True               # False: another random stream, numbers differ
    engine: bool = False                   # the engine's own formulation
    verdict: str = ""                      # what became of it, and why (the page's list)


FORMULATIONS = [
    Formulation("the engine's (`Env.unroll` from `Env.unroll_from` rollouts on)", engine=True),
    Formulation("one step an iteration (`unroll` 1, the engine before 2026-12-18)", unroll=1,
                verdict="kept for every environment but the synthetic problem (`Env.unroll` "
                "defaults to 1): RobBa's update was no faster unrolled and the helicopter's "
                "step is its substeps' loop, so unrolling only lengthens their compile"),
    Formulation("`unroll` 2", unroll=2,
                verdict="kept for the synthetic problem from 1024 rollouts on (`unroll = 2`, "
                "`unroll_from = 1024` in envs/synthetic.py): fewer kernels a step, the same "
                "numbers bit for bit, a faster update at large batches; below, the time is "
                "level within the noise and the longer compile (the default run's cold "
                "start) is not worth it"),
    Formulation("`unroll` 5", unroll=5,
                verdict="dropped: the fewest kernels a step, but XLA recomputes the steps' "
                "shared producers in each kernel, so large batches run slower and the compile "
                "is longer still"),
    Formulation("the engine's, its carry packed into one array per dtype", patch=packed_carry,
                verdict="dropped: XLA:CPU does not fuse the concatenation with the carry's "
                "producers, so it adds kernels instead of merging them"),
    Formulation("the engine's, rollouts last (`algo.rollout_axis = \"last\"`)",
                sets=('algo.rollout_axis="last"',),
                verdict="unchanged: the environment's `rollouts_last` decides (the layout "
                "table of bench_results.md); the same numbers either way"),
    Formulation("the engine's, blocks of 25 steps (`algo.rng_block = 25`)",
                sets=("algo.rng_block=25",), same_stream=False,
                verdict="dropped: more blocks, more draws' kernels a step"),
    Formulation("the engine's, blocks of 100 steps (`algo.rng_block = 100`)",
                sets=("algo.rng_block=100",), same_stream=False,
                verdict="not adopted: within noise of 50 steps, twice the block's draws held "
                "at once, and another random stream (every seeded result would move)"),
    Formulation("the engine's, compiled by XLA:CPU's classic emitters",
                options={"xla_cpu_use_fusion_emitters": False},
                verdict="dropped: a shorter compile, but RobBa's numbers change and the large "
                "synthetic update runs slower"),
    Formulation("the engine's, the last live rollouts in a narrower batch "
                "(`algo.narrow = true`)", sets=("algo.narrow=true",),
                verdict="kept as a setting, off by default: it pays when most rollouts end "
                "long before T_max, and it adds a second rollout loop to every update's "
                "compile (the helicopter's doubles), where most configs gain nothing (its "
                "kernels a step add the two loops', of which a step runs one)"),
]


# --- programs ------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Program:
    label: str
    config: str
    sets: tuple[str, ...]
    kind: str = "update"                   # "update" or "iteration" (the training loop's body)
    c_threads: int | None = None           # the C reference's threads beside it (synthetic)
    formulations: tuple[int, ...] | None = None   # indices into FORMULATIONS (None: all)


SYNTHETIC = ('algo.name="mcem"', "algo.T_max=100", "algo.H=100", "algo.sigma=0.1",
             "env.noise=0.003", "policy.theta0=[-1.0, -1.0]")   # scripts/bench.py's settings
PROGRAMS = [
    Program("synthetic, MCEM update, m = 64", "synthetic.toml", SYNTHETIC + ("algo.rollouts=64",),
            c_threads=1, formulations=tuple(range(9))),
    Program("synthetic, MCEM update, m = 1024", "synthetic.toml",
            SYNTHETIC + ("algo.rollouts=1024",), c_threads=0, formulations=tuple(range(9))),
    Program("synthetic, MCEM update, m = 4096", "synthetic.toml",
            SYNTHETIC + ("algo.rollouts=4096",), c_threads=0, formulations=tuple(range(9))),
    Program("`mcem-jax run configs/synthetic.toml`: one iteration of its 10 seeds "
            "(evaluation and update)", "synthetic.toml", (), kind="iteration",
            formulations=tuple(range(9))),
    Program("synthetic, MCEM update, m = 50, delta 0.99, T_max = 1000 (most rollouts end "
            "early)", "synthetic.toml", SYNTHETIC[:1] + SYNTHETIC[3:] + (
                "algo.rollouts=50", "algo.T_max=1000", "algo.H=1000", "algo.delta=0.99"),
            formulations=(0, 1, 9)),
    Program("RobBa, MCEM update, m = 64", "robba.toml", ('algo.name="mcem"', "algo.rollouts=64"),
            formulations=(0, 1, 2, 3, 4, 8)),
    Program("helicopter, MCEM update, m = 64", "helicopter.toml",
            ('algo.name="mcem"', "algo.rollouts=64", 'algo.line_search="off"', "algo.elite=0"),
            formulations=(0, 1, 2)),
]


def build(program: Program, f: Formulation):
    """``(fn, args, steps_per_iteration of each rollout loop, unroll)`` of ``program`` under
    ``f``."""
    run = load_runs(ROOT / "configs" / program.config, list(program.sets + f.sets))[0]
    env = (run.env if f.unroll is None else
           dataclasses.replace(run.env, unroll=f.unroll, unroll_from=1))
    run = dataclasses.replace(run, env=env)
    # the steps an iteration of the program's loops (the evaluation's batch, smaller than the
    # update's, is below any environment's unroll_from that the update's is below)
    unroll = steps_per_iteration(env, run.config.rollouts)
    hp = jax.tree.map(jnp.asarray, run.hparams)
    theta0 = jnp.asarray(run.theta0, jnp.float32)
    if program.kind == "update":
        alg = run.method.make(run.env, run.policy, run.config)
        return (lambda s, k, h: alg.update(s, k, h)), (alg.init(theta0), prng.key(0, run.prng),
                                                      hp), unroll
    from mcem_jax.training.loop import make_step, seed_keys
    alg, step = make_step(run)
    states = jax.vmap(alg.init)(jnp.broadcast_to(theta0, (run.seeds,) + theta0.shape))
    fn = jax.vmap(step, in_axes=(0, 0, None, None))
    return fn, (states, seed_keys(run), jnp.int32(0), hp), unroll


def measure(program: Program, args) -> list[dict]:
    chosen = [FORMULATIONS[i] for i in (program.formulations or range(len(FORMULATIONS)))]
    built = []
    for f in chosen:
        with f.patch() if f.patch else contextlib.nullcontext():
            fn, fargs, unroll = build(program, f)
            fresh = lambda *a, fn=fn: fn(*a)          # noqa: E731 -- one trace per formulation
            t = time.perf_counter()
            lowered = jax.jit(fresh).lower(*fargs)
            compiled = lowered.compile(f.options) if f.options else lowered.compile()
            compile_s = time.perf_counter() - t
        out = jax.block_until_ready(compiled(*fargs))
        built.append(dict(f=f, compiled=compiled, args=fargs, out=out, compile_s=compile_s,
                          kernels=hlo_kernels.kernels_per_step(compiled.as_text(), unroll)))
        print(f"  {f.label}: {built[-1]['kernels']:.1f} kernels a step, compile "
              f"{compile_s:.2f} s", flush=True)
    rounds = []
    for _ in range(args.rounds):
        r = []
        for b in built:
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                jax.block_until_ready(b["compiled"](*b["args"]))
                times.append(time.perf_counter() - t)
            r.append(float(np.median(times)))
        rounds.append(r)
    rounds = np.asarray(rounds)
    base = jax.tree.leaves(built[0]["out"])
    rows = []
    for i, b in enumerate(built):
        same = all(np.array_equal(np.asarray(x), np.asarray(y))
                   for x, y in zip(base, jax.tree.leaves(b["out"])))
        rows.append(dict(label=b["f"].label, engine=b["f"].engine, same_stream=b["f"].same_stream,
                         kernels_per_step=b["kernels"], compile_s=b["compile_s"],
                         time_s=float(np.median(rounds[:, i])),
                         ratio=float(np.median(rounds[:, i] / rounds[:, 0])),
                         same_numbers=same))
    return rows


def c_reference_s(program: Program) -> float | None:
    """The C reference's time per iteration on the program's batch, if it has one."""
    if program.c_threads is None:
        return None
    sys.argv = [sys.argv[0]]
    import bench
    exe = bench.build_c()
    if exe is None:
        return None
    m = int(next(s.split("=")[1] for s in program.sets if s.startswith("algo.rollouts=")))
    threads = program.c_threads or (os.cpu_count() or 1)
    return float(np.median([bench.c_iteration_s(exe, m, 200 if m < 1000 else 20, threads)
                            for _ in range(3)]))


def page(rec: dict) -> str:
    lines = [f"Machine: {rec['machine']}. Date {rec['date']}, commit {rec['commit']}.",
             f"Command: `{rec['command']}`. Median over {rec['rounds']} rounds of the median of "
             f"{rec['repeats']} calls.", "",
             "# Formulations of the rollout loop", "",
             "Each program compiled once per formulation, then timed in rounds (every "
             "formulation back to back in a round); the ratio is the median over rounds of each "
             "round's ratio to the engine's. Kernels a step: what one iteration of each rollout "
             "loop runs (its draws, its steps, the loops inside a step), over its steps, summed "
             "over the program's rollout loops (`scripts/hlo_kernels.py`). Same numbers: every "
             "output equal to the engine's bit for bit (a formulation with another random "
             "stream gives other numbers by design). See [benchmarks](benchmarks.md) for what "
             "was kept.", ""]
    for p in rec["programs"]:
        lines += [f"### {p['label']}", ""]
        if p.get("c_s"):
            lines += [f"The C reference on the same batch "
                      f"({'1 thread' if p['c_threads'] == 1 else 'all cores'}): "
                      f"{p['c_s'] * 1e3:.3f} ms.", ""]
        c = "| / C " if p.get("c_s") else ""
        lines += [f"| formulation | kernels a step | time | / the engine's {c}| compile | same "
                  "numbers |", "|---|---|---|---|" + ("---|" if c else "") + "---|---|"]
        for r in p["rows"]:
            same = ("yes" if r["same_numbers"] else "**no**") if r["same_stream"] else \
                "another stream"
            cc = f"| {r['time_s'] / p['c_s']:.2f}x " if p.get("c_s") else ""
            name = f"**{r['label']}**" if r["engine"] else r["label"]
            lines.append(f"| {name} | {r['kernels_per_step']:.1f} | {r['time_s'] * 1e3:.3f} ms | "
                         f"{r['ratio']:.2f}x {cc}| {r['compile_s']:.2f} s | {same} |")
        lines.append("")
    lines += ["## What became of each", "",
              "Each formulation's kernels a step and time (against the engine's, median of the "
              "rounds' ratios) on every program it was measured on.", ""]
    for f in FORMULATIONS:
        if f.engine:
            continue
        got = [(p["label"], r) for p in rec["programs"] for r in p["rows"] if r["label"] == f.label]
        if not got:
            continue
        base = {p["label"]: p["rows"][0] for p in rec["programs"]}
        said = "; ".join(f"{label.split(':')[0]}: {r['kernels_per_step']:.1f} kernels a step "
                         f"(the engine's {base[label]['kernels_per_step']:.1f}), "
                         f"{r['ratio']:.2f}x the time" for label, r in got)
        lines.append(f"- **{f.label}**: {f.verdict}. {said}.")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="2 rounds, the first program only")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite formulations.md from formulations.json (no measurement)")
    args = ap.parse_args()
    if args.page_only:
        OUT.with_suffix(".md").write_text(page(json.loads(OUT.with_suffix(".json").read_text()))
                                          + "\n")
        return
    if args.quick:
        args.rounds = 2
    sys.argv = [sys.argv[0]]
    import bench
    rec = dict(machine=f"{bench.cpu_name()}, {os.cpu_count()} cores; {machine()}",
               date=time.strftime("%Y-%m-%d"), commit=git_commit() or "unknown",
               rounds=args.rounds,
               repeats=args.repeats,
               command="python scripts/bench_formulations.py" + (" --quick" if args.quick else ""),
               programs=[])
    for program in PROGRAMS[:1] if args.quick else PROGRAMS:
        print(program.label, flush=True)
        rows = measure(program, args)
        rec["programs"].append(dict(label=program.label, c_threads=program.c_threads,
                                    c_s=c_reference_s(program), rows=rows))
    OUT.with_suffix(".json").write_text(json.dumps(rec, indent=1))
    OUT.with_suffix(".md").write_text(page(rec) + "\n")
    print(f"wrote {OUT.with_suffix('.md').relative_to(ROOT)}")


if __name__ == "__main__":
    main()
