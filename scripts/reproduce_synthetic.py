"""Reproduce the thesis's synthetic-problem figures and tabulate them.

    python scripts/reproduce_synthetic.py [--seeds 10] [--out docs]

For each config (figs 3.1-3.8) it trains every variant over ``--seeds``
seeds, saves the learning curves to ``OUT/img/<config>.png`` and writes
``OUT/synthetic_results.md``: mean +- standard deviation over seeds of the
deterministic policy's return (10 rollouts of 100 steps, no exploration) at
fixed iterations, and the number of iterations, and of rollouts (line-search
rollouts included), until a seed first reaches a threshold. For the sparse
problem (figs 3.9-3.10) it computes the landscape and trains from every start
of ``configs/fig3_10.toml``. The verdicts in docs/REPRODUCTION.md are read
off these numbers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
from optimum import load as load_optimum
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.plots import learning_curves
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ["fig3_1", "fig3_2", "fig3_3", "fig3_4", "fig3_5", "fig3_6", "fig3_7", "fig3_8",
           "fig3_10"]
AT = [5, 10, 25, 50, 100]
THRESHOLDS = {"fig3_1": 60.0, "fig3_2": 60.0, "fig3_3": 60.0, "fig3_4": 40.0, "fig3_5": 40.0,
              "fig3_6": 40.0, "fig3_7": 10.0, "fig3_8": 10.0, "fig3_10": 30.0}
SPARSE_AT = [50, 100, 300]


def optimum_by_setting(docs: Path) -> dict:
    """``{(noise, sparse): J*}`` from ``scripts/optimum.py``'s ``optimum.json`` ({} if absent)."""
    return {(round(r["noise"], 6), name.startswith("sparse")): r["J"]
            for name, r in load_optimum(docs).items()}


def jstar_of(run, optimum: dict):
    env = run.hparams.env
    return optimum.get((round(float(env.noise), 6), bool(getattr(env, "sparse", False))))


def fraction(y, J):
    """``mean / J*`` of the seeds' returns (and their sd / J*), or '-' without J*."""
    return "-" if J is None else f"{y.mean() / J:.3f} +- {y.std() / J:.3f}"


def iterations_to(y, level):
    """Per seed, the first iteration whose return reaches ``level`` (inf if never)."""
    hit = y >= level
    return np.where(hit.any(1), hit.argmax(1), np.inf)


def rollouts_to(res, level):
    """Per seed, the rollouts used (line search included) until the return reaches ``level``."""
    its = iterations_to(res["eval_return"], level)
    used = res["rollouts"]
    return np.array([used[s, int(k)] if np.isfinite(k) else np.inf for s, k in enumerate(its)])


def median_or_never(x):
    reached = np.isfinite(x)
    med = f"{np.median(x):.0f}" if reached.sum() * 2 > len(x) else "never (median)"
    return med, f"{reached.sum()}/{len(x)}"


def sparse_section(stem, seeds, out, record, optimum):
    """Claim 7: the landscape, and MCEM with and without the 2 best from every start."""
    from mcem_jax.experiments.config import load_landscape
    from mcem_jax.experiments.landscape import paths, value_grid
    from mcem_jax.experiments.plots import curves_by_start, landscape

    runs, spec = load_landscape(ROOT / "configs" / f"{stem}.toml", [f"train.seeds={seeds}"])
    level = THRESHOLDS[stem]
    panels, by_start, table = [], [], {}
    for run in runs:
        xs, ys, V = value_grid(run, spec, jax.random.key(run.seed))
        trained = paths(run, spec)
        from_starts = [(tuple(r.theta0.tolist()), res) for r, res in trained]
        panels.append((run.label, xs, ys, V, from_starts))
        by_start.append((run.label, from_starts))
        for r, res in trained:
            y = res["eval_return"]
            its = iterations_to(y, level)
            table.setdefault(tuple(r.theta0.tolist()), {})[run.label] = (y, its)
            record[f"{stem}/{r.name}"] = dict(mean=y.mean(0).tolist(), sd=y.std(0).tolist(),
                                              iterations_to_threshold=its.tolist())
            print(f"{stem} {r.label:40s} start {y[:, 0].mean():5.1f} -> {y[:, -1].mean():5.1f} "
                  f"+- {y[:, -1].std():.1f}  it->{level}: {' '.join(median_or_never(its))}", flush=True)
        record[f"{stem}/{run.name}/grid_max"] = float(V.max())
    title = runs[0].resolved["title"]
    landscape(panels, out / "img" / f"{stem}_landscape.png", title=title, params=spec.params)
    curves_by_start(by_start, out / "img" / f"{stem}_curves.png", title=title)
    labels = [r.label for r in runs]
    J = jstar_of(runs[0], optimum)
    lines = [f"## {title}", "",
             f"`configs/{stem}.toml`; `mcem-jax landscape configs/{stem}.toml`. Plots "
             f"`img/{stem}_landscape.png` (J(theta) on a {spec.grid[0]}x{spec.grid[1]} grid, "
             f"{spec.rollouts} rollouts per point; every seed's path) and `img/{stem}_curves.png`. "
             f"Grid maximum {max(float(p[3].max()) for p in panels):.1f}"
             + (f"; J* = {J:.2f} (optimum.md)." if J is not None else "."), "",
             "| start | J(start) | " + " | ".join(f"{lab}: it {k}" for lab in labels for k in SPARSE_AT)
             + " | " + " | ".join(f"{lab}: it {SPARSE_AT[-1]} / J*" for lab in labels)
             + " | " + " | ".join(f"{lab}: iterations to {level:g}" for lab in labels) + " |",
             "|---|---|" + "---|" * (len(labels) * (len(SPARSE_AT) + 2))]
    for start, by_label in table.items():
        y0 = next(iter(by_label.values()))[0]
        cells = [f"{by_label[lab][0][:, k].mean():.1f} +- {by_label[lab][0][:, k].std():.1f}"
                 for lab in labels for k in SPARSE_AT]
        its = ["{} ({} seeds)".format(*median_or_never(by_label[lab][1])) for lab in labels]
        fr = [fraction(by_label[lab][0][:, SPARSE_AT[-1]], J) for lab in labels]
        lines.append(f"| {list(start)} | {y0[:, 0].mean():.1f} | " + " | ".join(cells) + " | "
                     + " | ".join(fr) + " | " + " | ".join(its) + " |")
    return lines + [""]


def main():
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--only", nargs="*", default=CONFIGS)
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    lines = ["# Synthetic problem: measured results",
             "",
             f"Generated by `python scripts/reproduce_synthetic.py --seeds {args.seeds}` at commit "
             f"`{commit}` on {time.strftime('%Y-%m-%d')} ({machine()}, "
             f"{jax.device_count()} device(s)).",
             "",
             "Return = mean undiscounted reward sum of the deterministic policy over 100 steps "
             "(10 evaluation rollouts, dynamics noise on). Cells: mean +- sd over seeds. "
             "'/ J*': the final return as a fraction of the setting's optimum J* "
             "(`scripts/optimum.py`, [optimum.md](optimum.md)).",
             ""]
    record = {}
    optimum = optimum_by_setting(out)
    for stem in args.only:
        if stem == "fig3_10":
            lines += sparse_section(stem, args.seeds, out, record, optimum)
            continue
        runs = load_runs(ROOT / "configs" / f"{stem}.toml", [f"train.seeds={args.seeds}"])
        curves, rows = [], []
        for run in runs:
            t0 = time.perf_counter()
            res = train(run, progress=False)
            curves.append((run.label, res))
            y = res["eval_return"]
            its = iterations_to(y, THRESHOLDS[stem])
            ros = rollouts_to(res, THRESHOLDS[stem])
            cells = [f"{y[:, k].mean():.1f} +- {y[:, k].std():.1f}" for k in AT if k < y.shape[1]]
            med, frac = median_or_never(its)
            rmed, _ = median_or_never(ros)
            per_it = np.diff(res["rollouts"], axis=1).mean()
            ls_cell = "-"
            if "ls_multiple" in res:
                j = res["ls_multiple"]
                ls_cell = (f"mean {j.mean():.2f}; 0 in {100 * (j == 0).mean():.0f}%, "
                           f">1 in {100 * (j > 1).mean():.0f}%")
                record_ls = dict(ls_mean=float(j.mean()), ls_zero=float((j == 0).mean()))
            J = jstar_of(run, optimum)
            rows.append(f"| {run.label} | " + " | ".join(cells) + f" | {fraction(y[:, -1], J)}"
                        + f" | {med} ({frac} seeds) | {rmed} | {per_it:.0f} | {ls_cell} |")
            record[f"{stem}/{run.name}"] = dict(mean=y.mean(0).tolist(), sd=y.std(0).tolist(),
                                                iterations_to_threshold=its.tolist(),
                                                rollouts_to_threshold=ros.tolist(),
                                                rollouts_per_iteration=float(per_it),
                                                final=y[:, -1].tolist(), jstar=J,
                                                **(record_ls if "ls_multiple" in res else {}))
            print(f"{stem:8s} {run.label:22s} " + "  ".join(cells)
                  + f"  it->{THRESHOLDS[stem]}: {med}  rollouts: {rmed} ({per_it:.0f}/it)  "
                  f"({time.perf_counter() - t0:.1f} s)", flush=True)
        title = runs[0].resolved["title"]
        learning_curves(curves, out / "img" / f"{stem}.png", title=title)
        J = jstar_of(runs[0], optimum)
        lines += [f"## {title}", "", f"`configs/{stem}.toml`, plot `img/{stem}.png`"
                  + (f"; J* = {J:.2f} ([optimum.md](optimum.md))" if J is not None else ""), "",
                  "| variant | " + " | ".join(f"it {k}" for k in AT) + f" | it {AT[-1]} / J*"
                  + f" | iterations to return >= {THRESHOLDS[stem]:g} (median) | rollouts to it "
                  "(median) | rollouts per iteration | line-search multiple j* |",
                  "|---|" + "---|" * (len(AT) + 5), *rows, ""]
    write_text(out / "synthetic_results.md", "\n".join(lines))
    write_text(out / "synthetic_results.json", json.dumps(record))
    print(f"wrote {out / 'synthetic_results.md'}")


if __name__ == "__main__":
    main()
