"""A problem nobody here wrote: brax's ``inverted_pendulum`` learned with PoWER from a config.

    python scripts/reproduce_brax.py [--seeds 5] [--out docs]

Trains ``configs/brax_inverted_pendulum.toml`` (``env.name = "brax:inverted_pendulum"``, a
linear policy from zero gains) over ``--seeds`` seeds and writes ``OUT/brax_results.md`` and
``.json`` (final return over seeds, as a fraction of the 200-step maximum, and the iteration
each seed first reached it) and ``OUT/img/brax_inverted_pendulum.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.plots import learning_curves
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "brax_inverted_pendulum.toml"


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    run = load_runs(CONFIG, [f"train.seeds={args.seeds}"])[0]
    t0 = time.perf_counter()
    res = train(run, progress=False)
    wall = time.perf_counter() - t0
    best = float(run.resolved["train"]["eval_steps"])          # reward 1 per step alive
    y = res["eval_return"]
    reached = [int(np.argmax(row >= best)) if np.any(row >= best) else None for row in y]
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=f"python scripts/reproduce_brax.py --seeds {args.seeds}",
                  config=str(CONFIG.relative_to(ROOT)), seeds=args.seeds,
                  iterations=run.iterations, rollouts_per_iteration=run.config.rollouts,
                  start_mean=float(y[:, 0].mean()), final_mean=float(y[:, -1].mean()),
                  final_sd=float(y[:, -1].std()), optimum=best,
                  final_fraction=float(y[:, -1].mean() / best), first_at_optimum=reached,
                  wall_s=wall, first_iteration_s=float(res["first_iteration_s"]))
    write_text(out / "brax_results.json", json.dumps(report, indent=1))
    learning_curves([("PoWER, linear policy", res)], out / "img" / "brax_inverted_pendulum.png",
                    title=f"brax inverted_pendulum ({args.seeds} seeds)")
    hit = [r for r in reached if r is not None]
    md = ["# brax's inverted pendulum, learned with PoWER from a config",
          "",
          f"Produced by `{report['command']}` at commit {report['commit']} on "
          f"{report['machine']}, {report['date']}, from `{report['config']}`.",
          "",
          "| seeds | iterations x rollouts | return at the start | final return (mean +- sd) "
          "| fraction of the maximum (200) | seeds at the maximum, first iteration |",
          "|---|---|---|---|---|---|",
          f"| {args.seeds} | {run.iterations} x {run.config.rollouts} | "
          f"{report['start_mean']:.1f} | {report['final_mean']:.1f} +- {report['final_sd']:.1f} "
          f"| {report['final_fraction']:.3f} | {len(hit)} of {args.seeds}"
          + (f", median {int(np.median(hit))}" if hit else "") + " |",
          "",
          f"Wall time {wall:.0f} s on this machine (first iteration, compile included: "
          f"{report['first_iteration_s']:.0f} s).",
          "",
          "![learning curves](img/brax_inverted_pendulum.png)", ""]
    write_text(out / "brax_results.md", "\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
