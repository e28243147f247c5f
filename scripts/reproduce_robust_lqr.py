"""Robust training on the LQR plant with a drawn actuator gain: nominal, a gain per rollout,
shared scenarios and the CVaR over them, each controller flown on held-out gains (issue 46).

    python scripts/reproduce_robust_lqr.py [--seeds 5] [--out docs]

Every variant of ``configs/lqr_robust.toml`` (PoWER and CMA-ES: on the nominal gain, on a
gain drawn per rollout, on 8 shared scenarios, with a CVaR of 50% and 25% over them, with fixed
scenarios; PoWER also with EPOpt's CVaR over single rollouts) is trained over ``--seeds``
seeds. Each seed's final controller flies 10 deterministic episodes on each of the 9 gains of
``configs/lqr_models/gains.toml`` (:func:`mcem_jax.experiments.testset.fly_controllers`, one
key for all). A seed's *worst case* is its lowest mean score over the gains; the table gives
its mean and sd over seeds, beside the mean over gains and the CVaR at 25% over them. The best
worst case a linear controller can reach is found by a grid search over the two gains
(``--grid`` points a side), and each variant's fraction of the way from the start to it is
given. The verdicts compare each CVaR variant with the nominal- and per-rollout-trained ones of
its method by the difference of the mean worst cases and its standard error (Welch), computed,
not typed.

Writes ``OUT/robust_lqr_results.md`` and ``.json`` and ``OUT/img/robust_lqr.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from provenance import git_commit, machine  # noqa: E402

from mcem_jax.core.randomize import nominal, read_models  # noqa: E402
from mcem_jax.experiments.config import load_runs  # noqa: E402
from mcem_jax.experiments.testset import fly_controllers, tail  # noqa: E402
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text  # noqa: E402
from mcem_jax.training.loop import train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "lqr_robust.toml"
GAINS = ROOT / "configs" / "lqr_models" / "gains.toml"
EPISODES, SEED = 10, 2024


def worst_cases(run, thetas, gains):
    """Per seed: the worst mean score over the gains, the mean over them, the CVaR at 25%;
    and the mean score per gain over seeds."""
    t = fly_controllers(run, thetas, gains, episodes=EPISODES, seed=SEED)
    by = np.nan_to_num(t.score.mean(axis=2), nan=-np.inf)           # (S, gains)
    return dict(worst=by.min(1).tolist(), mean=by.mean(1).tolist(),
                cvar25=[tail(row, 0.25) for row in by], per_gain=by.mean(0).tolist())


def grid_optimum(run, gains, n: int) -> dict:
    """The linear controller with the best worst case over ``gains`` on an ``n x n`` grid of
    its two gains in [-16, -2] (the region every method ends in)."""
    axis = np.linspace(-16.0, -2.0, n)
    thetas = np.array([[a, b] for a in axis for b in axis])
    got = worst_cases(run, dict(enumerate(thetas)), gains)
    i = int(np.argmax(got["worst"]))
    return dict(theta=thetas[i].tolist(), worst=got["worst"][i], grid=n)


def welch(a, b):
    """``(mean(a) - mean(b), its standard error)`` of two samples over seeds."""
    a, b = np.asarray(a), np.asarray(b)
    if np.all(np.isfinite(a)) and not np.all(np.isfinite(b)):
        return math.inf, 0.0                    # b is unstable on a held-out gain, a is not
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size) if a.size > 1 else 0.0
    return float(a.mean() - b.mean()), se


def num(x: float) -> str:
    """A score: two decimals, or three significant digits once a controller has blown up."""
    return "-inf" if not np.isfinite(x) else (f"{x:.2f}" if abs(x) < 1e4 else f"{x:.3g}")


def verdicts(rows: dict, best: dict) -> list[str]:
    """Per method: each CVaR variant against the nominal- and per-rollout-trained ones."""
    out = []
    for method in ("PoWER", "CMA-ES"):
        mine = {k: r for k, r in rows.items() if r["label"].startswith(method)}
        base = {k: r for k, r in mine.items() if "CVaR" not in r["label"]
                and "scenarios" not in r["label"]}
        for k, r in mine.items():
            if "CVaR" not in r["label"] or "EPOpt" in r["label"]:
                continue
            parts, well = [], True
            for b in base.values():
                d, se = welch(r["worst"], b["worst"])
                # by the means, or seed for seed (a blown-up seed makes the means' error huge)
                well &= (d > 2 * se and d > 0) or min(r["worst"]) > max(b["worst"])
                parts.append(f"{'+' if d > 0 else ''}{num(d)} +- {num(se)} against "
                             f"{b['label']}")
            out.append(f"- **{r['label']}**: worst case {num(np.mean(r['worst']))}; "
                       + "; ".join(parts) + " (difference of the means +- its standard error): "
                       + ("**well above both** (by more than 2 standard errors, or every seed "
                          "above every seed)." if well else
                          "**not well above both** (2 standard errors or less, and not every "
                          "seed above every seed)."))
        for b in base.values():
            w = float(np.mean(b["worst"]))
            if b["fraction"] > 0:
                out.append(f"- {b['label']} reaches {b['fraction']:.2f} of the best worst case "
                           f"({num(w)} against {num(best['worst'])}): "
                           f"{num(best['worst'] - w)} is left for any variant to gain.")
    return out


def plot(rows: dict, gains, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, method in zip(axes, ("PoWER", "CMA-ES")):
        for r in rows.values():
            if r["label"].startswith(method):
                y = np.clip(r["per_gain"], -60, None)
                ax.plot(gains, y, marker="o", label=r["label"].split(", ", 1)[1])
        ax.set_title(method)
        ax.set_xlabel("actuator gain (held out)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("mean score over seeds (clipped at -60)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--grid", type=int, default=57)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--set", action="append", default=[], help="a config override (testing)")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite the page and picture from OUT/robust_lqr_results.json")
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    if args.page_only:
        write_page(out, json.loads((out / "robust_lqr_results.json").read_text()))
        return
    t0 = time.perf_counter()
    runs = load_runs(CONFIG, [f"train.seeds={args.seeds}", *args.set])
    gains = read_models(GAINS, runs[0].env, nominal(runs[0].hparams.env))
    start = worst_cases(runs[0], {0: runs[0].theta0}, gains)["worst"][0]
    best = grid_optimum(runs[0], gains, args.grid)
    rows = {}
    for run in runs:
        t = time.perf_counter()
        res = train(run, progress=False)
        thetas = {s: th for s, th in enumerate(np.asarray(res["theta"])[:, -1])}
        got = worst_cases(run, thetas, gains)
        w = np.asarray(got["worst"])
        rows[run.name] = dict(label=run.label, **got, theta=np.asarray(res["theta"])[:, -1]
                              .mean(0).tolist(),
                              env_steps=int(np.asarray(res["env_steps"])[0, -1]),
                              fraction=float((w.mean() - start) / (best["worst"] - start)),
                              wall_s=time.perf_counter() - t)
        print(f"{run.label:44s} worst {w.mean():9.3f} +- {w.std():7.3f}", flush=True)
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=f"python scripts/reproduce_robust_lqr.py --seeds {args.seeds}",
                  seeds=args.seeds, gains=gains["gain"].tolist(), start_worst=start,
                  optimum=best, variants=rows, wall_s=time.perf_counter() - t0)
    write_text(out / "robust_lqr_results.json", json.dumps(report, indent=1))
    write_page(out, report)


def write_page(out: Path, report: dict) -> None:
    rows, best, start = report["variants"], report["optimum"], report["start_worst"]
    plot(rows, report["gains"], out / "img" / "robust_lqr.png")
    f = num
    md = ["# Robust training on the LQR plant (generated)", "",
          f"Made by `{report['command']}` at commit `{report['commit']}` on {report['date']} "
          f"({report['machine']}), in {report['wall_s'] / 60:.1f} minutes. Config "
          "`configs/lqr_robust.toml`; held-out gains `configs/lqr_models/gains.toml` "
          f"({', '.join(f'{g:g}' for g in report['gains'])}).", "",
          "Score = the return of one deterministic 50-step episode (the cost negated), the mean "
          f"of {EPISODES} per gain (one key for every controller). A seed's worst case is its "
          "lowest mean over the 9 gains; the columns give mean +- sd over seeds. The best worst "
          f"case of a linear controller, by a {best['grid']} x {best['grid']} grid over its "
          f"gains, is {best['worst']:.2f} at {np.round(best['theta'], 2).tolist()}; the start "
          f"(zero gains) has {start:.2f}; 'of the best' is the fraction of that gap closed. "
          "-inf: a controller unstable on a held-out gain.", "",
          "| variant | worst case | mean over gains | CVaR 25% over gains | of the best | "
          "env steps per seed | theta (mean) |", "|---|---|---|---|---|---|---|"]
    for r in rows.values():
        w, m, c = (np.asarray(r[k]) for k in ("worst", "mean", "cvar25"))
        sd = lambda x: num(x.std()) if np.all(np.isfinite(x)) else "-"
        md.append(f"| {r['label']} | {f(w.mean())} +- {sd(w)} | {f(m.mean())} +- {sd(m)} | "
                  f"{f(c.mean())} +- {sd(c)} | {num(r['fraction'])} | "
                  f"{r['env_steps'] / 1e6:.2f}M | {np.round(r['theta'], 2).tolist()} |")
    md += ["", "## Verdicts", "", *verdicts(rows, best), "",
           "Mean score per held-out gain: ![per gain](img/robust_lqr.png)"]
    write_text(out / "robust_lqr_results.md", "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
