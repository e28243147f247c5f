"""MCEM and PoWER against policy gradients, finite differences and CEM on the synthetic problem.

    python scripts/compare_methods.py [--seeds 10] [--iterations 100] [--out docs]

At each noise level (0.003, 0.01, 0.03), from theta0 = [0, 0], 50 rollouts per iteration:

* MCEM and PoWER, plain and with their accelerations (line search, best 2), and MCEM with
  exploration drawn once per rollout (as CEM's is), which have no learning rate;
* REINFORCE, G(PO)MDP, eNAC and finite differences with SGD and with Adam (optax). For each,
  a learning-rate sweep over ``LR_GRID`` (one compiled program: the rate is traced), the best
  rate by final return, then that rate and 0.3x and 3x of it (one more program). The noise
  levels are traced too, so each method is two compiled programs in all;
* CEM (population 50, the best 5, ``sigma`` 5, ``alpha`` 0.7), which has no learning rate.

The return is the deterministic policy's (10 rollouts of 100 steps), the learning curves are
against rollouts used. The script writes ``OUT/comparison_results.md`` (one table per noise
level: rollouts until a seed first reaches 90% of the best mean return any method reached,
final return, the sensitivity to the learning rate), ``OUT/comparison_results.json`` and
``OUT/img/compare_methods.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mcem_jax.config import load_runs
from mcem_jax.train import train_batch
from provenance import git_commit, machine

ROOT = Path(__file__).resolve().parents[1]
NOISES = [0.003, 0.01, 0.03]
# half-decade grids; a best rate on a grid's edge is reported as such
LR_GRID = {"sgd": [round(10.0 ** (k / 2), 6) for k in range(-10, 3)],      # 1e-5 .. 10
           "adam": [round(10.0 ** (k / 2), 6) for k in range(-6, 3)]}      # 1e-3 .. 10
GRADIENT = ["reinforce", "gpomdp", "enac", "fd"]
EM = {  # label -> overrides
    "MCEM": ['algo.name="mcem"'],
    "MCEM + line search + best 2": ['algo.name="mcem"', 'algo.line_search="sequential"',
                                    "algo.elite=2"],
    "MCEM, exploration per rollout": ['algo.name="mcem"', 'algo.exploration="episode"'],
    "PoWER": ['algo.name="power"'],
    "PoWER + line search + best 2": ['algo.name="power"', 'algo.line_search="sequential"',
                                     "algo.elite=2"],
    "CEM": ['algo.name="cem"', "algo.sigma=5.0", "algo.elite=5", "algo.cem_alpha=0.7"],
}


def base(noise: float, iterations: int, seeds: int) -> dict:
    return {"env": {"name": "synthetic", "noise": noise}, "policy": {"theta0": [0.0, 0.0]},
            "algo": {"rollouts": 50, "H": 100},
            "train": {"iterations": iterations, "seeds": seeds, "eval_rollouts": 10,
                      "eval_steps": 100}}


def final(res) -> np.ndarray:
    return res["eval_return"][:, -1]


def rollouts_to(res, level: float):
    """Per seed: rollouts used when the return first reaches ``level`` (NaN if never)."""
    y, used = res["eval_return"], res["rollouts"]
    out = []
    for s in range(y.shape[0]):
        hit = np.nonzero(y[s] >= level)[0]
        out.append(float(used[s, hit[0]]) if hit.size else np.nan)
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = {"commit": git_commit(), "machine": machine(), "date": time.strftime("%Y-%m-%d"),
              "command": f"python scripts/compare_methods.py --seeds {args.seeds} "
                         f"--iterations {args.iterations}", "noise": {}}
    # every noise level of a method is one program (noise is traced), and so is every rate
    entries = {noise: {} for noise in NOISES}
    cfgs = {noise: base(noise, args.iterations, args.seeds) for noise in NOISES}
    for label, sets in EM.items():
        for noise, res in zip(NOISES, train_batch([load_runs(cfgs[n], sets)[0] for n in NOISES],
                                                  progress=False)):
            entries[noise][label] = dict(result=res, lr=None)
        print(f"{label}: " + ", ".join(f"noise {n}: {final(entries[n][label]['result']).mean():.2f}"
                                       for n in NOISES), flush=True)
    for method in GRADIENT:
        for opt in ("sgd", "adam"):
            sets = [f'algo.name="{method}"', f'algo.optimizer="{opt}"']
            if method == "fd":
                sets.append("algo.sigma=0.5")       # perturbation size, the same for every rate
            grid = LR_GRID[opt]
            runs = [load_runs(cfgs[n], sets + [f"algo.lr={lr}"])[0] for n in NOISES for lr in grid]
            sweep = iter(train_batch(runs, progress=False))
            finals = {n: [float(final(next(sweep)).mean()) for _ in grid] for n in NOISES}
            best = {n: grid[int(np.nanargmax(finals[n]))] for n in NOISES}
            near = [load_runs(cfgs[n], sets + [f"algo.lr={f * best[n]}"])[0]
                    for n in NOISES for f in (0.3, 1.0, 3.0)]
            near_res = iter(train_batch(near, progress=False))
            label = f"{method} ({opt})"
            for n in NOISES:
                low, mid, high = next(near_res), next(near_res), next(near_res)
                edge = best[n] in (grid[0], grid[-1])
                entries[n][label] = dict(result=mid, lr=best[n], sweep=dict(zip(grid, finals[n])),
                                         low=float(final(low).mean()),
                                         high=float(final(high).mean()), edge=edge)
                print(f"noise {n}: {label}: best lr {best[n]:g} -> {final(mid).mean():.2f}; "
                      f"0.3x {entries[n][label]['low']:.2f}, 3x {entries[n][label]['high']:.2f}",
                      flush=True)
    curves = {}
    for noise in NOISES:
        best_any = max(float(e["result"]["eval_return"].mean(0).max())
                       for e in entries[noise].values())
        level = 0.9 * best_any
        rows = {}
        for label, e in entries[noise].items():
            res = e["result"]
            hit = rollouts_to(res, level)
            y = final(res)
            rows[label] = dict(lr=e["lr"], final_mean=float(y.mean()), final_sd=float(y.std()),
                               reached=int(np.sum(~np.isnan(hit))),
                               median_rollouts_to_90=(float(np.nanmedian(hit))
                                                      if np.any(~np.isnan(hit)) else None),
                               low=e.get("low"), high=e.get("high"), sweep=e.get("sweep"),
                               edge=e.get("edge", False))
            print(f"noise {noise}: {label:<32s} final {y.mean():7.2f} +- {y.std():5.2f}; "
                  f"{rows[label]['reached']}/{len(y)} seeds reach {level:.1f}", flush=True)
        report["noise"][str(noise)] = dict(best_any=best_any, level=level, methods=rows)
        curves[noise] = {label: e["result"] for label, e in entries[noise].items()}
    report["wall_s"] = time.perf_counter() - t0
    (out / "comparison_results.json").write_text(json.dumps(report, indent=1))
    write_markdown(report, args, out / "comparison_results.md")
    plot(curves, out / "img" / "compare_methods.png")
    print(f"wrote {out / 'comparison_results.md'}, .json, img/compare_methods.png "
          f"in {report['wall_s']:.0f} s")


def write_markdown(report, args, path: Path) -> None:
    lines = [f"# MCEM and PoWER against gradient methods and CEM (generated)", "",
             f"`{report['command']}`; commit {report['commit']}, {report['machine']}, "
             f"{report['date']}, {report['wall_s']:.0f} s. Synthetic problem from theta0 = "
             "[0, 0], 50 rollouts per iteration, deterministic return of 10 rollouts x 100 "
             f"steps, {args.seeds} seeds. Gradient methods at their best learning rate of the "
             "sweep; 'at 0.3x / 3x' is the final return with that rate scaled.", ""]
    for noise, block in report["noise"].items():
        lines += [f"## noise {noise}", "",
                  f"Best mean return any method reached: {block['best_any']:.2f}; the 90% level: "
                  f"{block['level']:.2f}.", "",
                  "| method | learning rate | final return (mean +- sd) | seeds reaching 90% | "
                  "median rollouts to 90% | final at 0.3x / 3x the rate |",
                  "|---|---|---|---|---|---|"]
        for label, r in block["methods"].items():
            lr = f"{r['lr']:g}" if r["lr"] is not None else "none"
            lr += " (grid's edge)" if r.get("edge") else ""
            to = f"{r['median_rollouts_to_90']:.0f}" if r["median_rollouts_to_90"] else "never"
            sens = f"{r['low']:.2f} / {r['high']:.2f}" if r["low"] is not None else ""
            lines.append(f"| {label} | {lr} | {r['final_mean']:.2f} +- {r['final_sd']:.2f} | "
                         f"{r['reached']} | {to} | {sens} |")
        lines.append("")
        lines.append("Learning-rate sweeps (final mean return per rate):")
        lines.append("")
        for label, r in block["methods"].items():
            if r["sweep"]:
                lines.append(f"- {label}: " + ", ".join(f"{lr:g}: {v:.2f}"
                                                        for lr, v in r["sweep"].items()))
        lines.append("")
    path.write_text("\n".join(lines))


def plot(curves, path: Path) -> None:
    from mcem_jax.plots import _save, plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 4.4), sharey=False,
                             squeeze=False)
    colors = plt.get_cmap("tab20").colors
    for ax, (noise, entries) in zip(axes[0], curves.items()):
        for c, (label, res) in zip(colors, entries.items()):
            y = np.asarray(res["eval_return"], float)
            x = np.mean(res["rollouts"], 0)
            style = "-" if label.startswith(("MCEM", "PoWER", "CEM")) else "--"
            ax.plot(x, y.mean(0), style, color=c, lw=1.3, label=label)
            ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), color=c, alpha=0.12,
                            lw=0)
        ax.set_title(f"noise {noise}", fontsize=10)
        ax.set_xlabel("rollouts used")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return of the deterministic policy")
    axes[0][-1].legend(fontsize=6.5, loc="center left", bbox_to_anchor=(1.01, 0.5))
    _save(fig, path, "MCEM and PoWER (solid) against gradient methods at their best learning "
                     "rate (dashed); mean and sd over seeds", tight=False)


if __name__ == "__main__":
    main()
