"""The sweep as one compiled program per algorithm against the same points run one by one.

    python scripts/bench_sweep.py [--iterations 30] [--repeats 3] [--out docs/bench_sweep.json]

The points are the noise study's (``configs/noise_study.toml``: noise x gamma x algorithm,
12 points x 10 seeds), trained (a) by ``train_grouped`` (what ``mcem-jax sweep`` runs: 2
programs, each a vmap over its 6 points of the vmap over seeds) and (b) by a Python loop of
``train(run)`` over the points (what a user without the sweep writes: each point compiles its
own program). Both in this one process, alternating, ``--repeats`` times; medians reported.
Wall time includes compilation (both compile afresh each repeat: no persistent cache), and
each is also reported without its first iteration (compile + first step), the steady state.
The results of (a) and (b) are checked to agree (to float rounding, which grows over
iterations).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_sweep_grid
from mcem_jax.experiments.sweep import expand
from mcem_jax.training.files import atomic
from mcem_jax.training.loop import group_runs, train, train_grouped

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "noise_study.toml"))
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench_sweep.json"))
    args = ap.parse_args()
    runs = [r for _, r in expand(args.config, load_sweep_grid(args.config),
                                 [f"train.iterations={args.iterations}"])]
    rec = {"sweep": [], "loop": [], "sweep_steady": [], "loop_steady": []}
    for rep in range(args.repeats):
        t = time.perf_counter()
        together, programs = train_grouped(runs, progress=False)
        rec["sweep"].append(time.perf_counter() - t)
        # programs run one after the other: steady state = wall minus each program's first
        # iteration, which every run of the program (group) reports alike
        rec["sweep_steady"].append(rec["sweep"][-1] - sum(
            together[idx[0]]["first_iteration_s"] for idx in group_runs(runs)))
        t = time.perf_counter()
        alone = [train(r, progress=False) for r in runs]
        rec["loop"].append(time.perf_counter() - t)
        rec["loop_steady"].append(rec["loop"][-1] - sum(r["first_iteration_s"] for r in alone))
        for a, b in zip(together, alone):   # equal to float rounding, which grows over iterations
            np.testing.assert_allclose(a["eval_return"][:, :2], b["eval_return"][:, :2],
                                       rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(a["eval_return"][:, -1].mean(), b["eval_return"][:, -1].mean(),
                                       rtol=5e-2, atol=0.5)
        print(f"repeat {rep + 1}: sweep {rec['sweep'][-1]:.1f} s ({programs} programs), "
              f"loop {rec['loop'][-1]:.1f} s ({len(runs)} programs)", flush=True)
    med = {k: float(np.median(v)) for k, v in rec.items()}
    S = runs[0].seeds
    report = dict(
        commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
        command=f"python scripts/bench_sweep.py --iterations {args.iterations} "
                f"--repeats {args.repeats}",
        points=len(runs), seeds=S, iterations=args.iterations, programs_sweep=programs,
        programs_loop=len(runs), runs=rec, median=med,
        speedup=med["loop"] / med["sweep"], speedup_steady=med["loop_steady"] / med["sweep_steady"])
    table = (f"`{report['command']}`; commit {report['commit']}, {report['machine']}, "
             f"{report['date']}. {len(runs)} points x {S} seeds x {args.iterations} iterations; "
             f"medians of {args.repeats}.\n\n"
             f"| | wall (compile included) | without each program's first iteration |\n"
             f"|---|---|---|\n"
             f"| sweep ({programs} programs) | {med['sweep']:.1f} s | {med['sweep_steady']:.1f} s |\n"
             f"| Python loop over points ({len(runs)} programs) | {med['loop']:.1f} s | "
             f"{med['loop_steady']:.1f} s |\n"
             f"| **speedup** | **{report['speedup']:.1f}x** | **{report['speedup_steady']:.1f}x** |\n")
    with atomic(args.out) as f:
        json.dump(report, f, indent=1)
    md = str(Path(args.out).with_suffix(".md"))
    with atomic(md) as f:
        f.write("# The noise study as a sweep against a loop over its points (generated)\n\n"
                + table)
    print(table)
    print(f"wrote {args.out}, {md}")


if __name__ == "__main__":
    main()
