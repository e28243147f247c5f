"""The ``mcem-jax`` command line.

    mcem-jax run CONFIG [--set section.key=value ...] [--seeds N] [--out DIR] [--quiet]

writes ``config.toml`` (the resolved config of every variant), ``metrics.csv``
(one row per variant, seed and iteration) and ``learning_curve.png`` into
``--out`` (default ``runs/<config name>-<time>``), and prints a summary.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np
import tomli_w

from mcem_jax.config import ConfigError, load_runs
from mcem_jax.train import TrainingError, train


def write_metrics(path: Path, results) -> None:
    with path.open("w", newline="") as f:
        w = None
        for run, res in results:
            S, N1 = res["eval_return"].shape
            d = res["theta"].shape[-1]
            if w is None:
                w = csv.writer(f)
                w.writerow(["variant", "seed", "iteration", "rollouts", "env_steps", "eval_return",
                            "explore_return"] + [f"theta_{j}" for j in range(d)])
            for s in range(S):
                for k in range(N1):
                    w.writerow([run.name, run.seed + s, k, int(res["rollouts"][s, k]),
                                int(res["env_steps"][s, k]), f"{res['eval_return'][s, k]:.6g}",
                                f"{res['explore_return'][s, k]:.6g}"]
                               + [f"{v:.6g}" for v in res["theta"][s, k]])


def summary_line(run, res) -> str:
    y = res["eval_return"]
    return (f"{run.label:<28s} return {y[:, 0].mean():8.3f} -> {y[:, -1].mean():8.3f} "
            f"+- {y[:, -1].std():.3f} (mean +- sd over {y.shape[0]} seeds, "
            f"{run.iterations} iterations, {int(res['rollouts'][:, -1].mean())} rollouts); "
            f"{res['wall_s']:.1f} s, first iteration (compile) {res['first_iteration_s']:.1f} s")


def cmd_run(args) -> int:
    from mcem_jax.plots import learning_curves

    overrides = list(args.set or [])
    if args.seeds is not None:
        overrides.append(f"train.seeds={args.seeds}")
    runs = load_runs(args.config, overrides)
    out = Path(args.out) if args.out else Path("runs") / f"{Path(args.config).stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(tomli_w.dumps(
        {"variants": {r.name: {"label": r.label, **_plain(r.resolved)} for r in runs}}))
    results = []
    for run in runs:
        res = train(run, progress=not args.quiet)
        results.append((run, res))
        print(summary_line(run, res), flush=True)
    write_metrics(out / "metrics.csv", results)
    title = runs[0].resolved.get("title") or Path(args.config).stem
    learning_curves([(r.label, res) for r, res in results], out / "learning_curve.png", title=title)
    print(f"wrote {out}/config.toml, metrics.csv, learning_curve.png")
    return 0


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mcem-jax", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train on a config, write metrics and a learning-curve plot")
    r.add_argument("config", help="a TOML config, e.g. configs/synthetic.toml")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value, e.g. --set algo.gamma=0.85 (repeatable)")
    r.add_argument("--seeds", type=int, help="number of seeds (overrides train.seeds)")
    r.add_argument("--out", help="output folder (default runs/<config>-<time>)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, TrainingError) as e:
        print(f"mcem-jax: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
