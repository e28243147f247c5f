"""The generalized helicopter: controllers learned in calm air and with the wind drawn per
rollout, each flown on 100 held-out winds (issue 32; the RL-Competition's generalized domain).

    python scripts/reproduce_generalized.py [--seeds 5] [--out docs] [--only VARIANT ...]
                                            [--variants VARIANT ...]
    python scripts/reproduce_generalized.py --draw-winds OUT_FOLDER   # the wind files, again

Every variant of ``configs/helicopter_generalized.toml`` (PoWER, MCEM and CMA-ES in calm air
and on the training winds; PoWER also on winds drawn from the whole range) is trained over
``--seeds`` seeds from the weak baseline. Then the baseline and every seed's final controller
fly one deterministic 6000-step flight on each of the 100 test winds of
``configs/winds/helicopter_test.csv`` (:func:`mcem_jax.experiments.testset.fly_controllers`, the same keys
for every controller: what differs is the controller), and ten in calm air.
``OUT/generalized_results.md`` gets per variant the calm-air score, the mean score per flight
over the test winds (mean +- sd over seeds), the worst wind, the crashed flights and the
training wall time; the verdicts on the issue's targets are computed, not typed.
``OUT/img/generalized_test.png`` shows each variant's mean score over the wind plane,
``OUT/img/generalized.png`` the learning curves (calm-air evaluation). Each finished variant
is kept in ``OUT/generalized_results.json`` at once; ``--only`` retrains those variants and
keeps the others.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from provenance import git_commit, machine

from mcem_jax.core.randomize import nominal, read_models
from mcem_jax.experiments.config import ConfigError, load_runs
from mcem_jax.experiments.plots import test_set
from mcem_jax.experiments.testset import fly_controllers
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "helicopter_generalized.toml"
WINDS = ROOT / "configs" / "winds"
STEPS = 6000           # one flight: ten minutes at 10 Hz
SEED = 12345           # the test flights' key (gusts)


def draw_winds(folder: Path, seed: int = 2009) -> None:
    """The training (10) and test (100) winds, each component uniform in [-5, 5] m/s, as the
    repository keeps them (``configs/winds/``)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for name, n in (("train", 10), ("test", 100)):
        w = rng.uniform(-5.0, 5.0, size=(n, 2))
        lines = [f"# {n} {name} winds of the generalized helicopter (m/s; the RL-Competition's "
                 "range,",
                 "# each component in [-1, 1] x 5), drawn once: numpy.random.default_rng(2009)"
                 ".uniform(-5, 5,",
                 "# (n, 2)), the 10 training winds first, then the 100 test winds. Kept as "
                 "drawn.", "wind_north,wind_east"] + [f"{a:.4f},{b:.4f}" for a, b in w]
        write_text(folder / f"helicopter_{name}.csv", "\n".join(lines) + "\n")


def trained_on(run) -> str:
    table = run.resolved["env"].get("randomize")
    if not table:
        return "calm air"
    if "models" in table:
        return f"{len(next(iter(table['models'].values())))} training winds"
    return ", ".join(f"{k} {next(iter(v))} {next(iter(v.values()))}" for k, v in table.items()
                     if isinstance(v, dict))


def main():
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--only", nargs="*", help="variants to (re)train (default: all)")
    ap.add_argument("--variants", nargs="+", metavar="VARIANT",
                    help="the config's variants to train and show (default: every one)")
    ap.add_argument("--set", action="append", default=[], help="a config override (testing)")
    ap.add_argument("--draw-winds", metavar="FOLDER", help="write the wind files and stop")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite the page and pictures from OUT/generalized_results.json")
    args = ap.parse_args()
    if args.draw_winds:
        draw_winds(Path(args.draw_winds))
        return
    try:
        runs = load_runs(CONFIG, [f"train.seeds={args.seeds}", *args.set])
    except ConfigError as e:          # a bad --set: one line, before anything is written
        print(f"--set: {e}", file=sys.stderr)
        sys.exit(2)
    if args.variants:
        unknown = sorted(set(args.variants) - {r.name for r in runs})
        if unknown:          # before anything is written
            print(f"--variants: unknown {unknown}; the config's: {[r.name for r in runs]}",
                  file=sys.stderr)
            sys.exit(2)
        runs = [r for r in runs if r.name in args.variants]
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    test = read_models(WINDS / "helicopter_test.csv", runs[0].env, nominal(runs[0].hparams.env))
    if args.page_only:
        write_page(out, runs, json.loads((out / "generalized_results.json").read_text()), test)
        return
    calm = {"wind_north": np.zeros(1), "wind_east": np.zeros(1)}
    json_path = out / "generalized_results.json"
    record = json.loads(json_path.read_text()) if json_path.is_file() else {}
    stamp = (f"`python scripts/reproduce_generalized.py --seeds {args.seeds}"
             f"{' ' + ' '.join('--set ' + s for s in args.set) if args.set else ''}"
             f"{' --variants ' + ' '.join(args.variants) if args.variants else ''}` at commit "
             f"`{git_commit()}` on {time.strftime('%Y-%m-%d')} ({machine()})")
    base = fly_controllers(runs[0], {0: runs[0].theta0}, test, episodes=1, steps=STEPS, seed=SEED)
    record["baseline"] = dict(base.summary(), per_model=base.per_model())
    for run in runs:
        if args.only and run.name not in args.only and run.name in record.get("variants", {}):
            continue
        t0 = time.perf_counter()
        res = train(run, progress=False)
        thetas = {run.seed + s: th for s, th in enumerate(res["theta"][:, -1])}
        tested = fly_controllers(run, thetas, test, episodes=1, steps=STEPS, seed=SEED)
        still = fly_controllers(run, thetas, calm, episodes=10, steps=STEPS, seed=SEED)
        calm_means = still.score.mean(axis=(1, 2))
        record.setdefault("variants", {})[run.name] = dict(
            label=run.label, method=run.method.name, trained_on=trained_on(run),
            summary=tested.summary(), per_model=tested.per_model(),
            per_seed_mean=tested.score.mean(axis=(1, 2)).tolist(),
            by_model=tested.score.mean(axis=(0, 2)).tolist(),
            calm=dict(mean=float(calm_means.mean()), sd=float(calm_means.std()),
                      crashes=int(still.crashed.sum()), flights=int(still.crashed.size)),
            theta=res["theta"][:, -1].tolist(), wall_s=float(res["wall_s"]),
            first_iteration_s=float(res["first_iteration_s"]),
            rollouts=res["rollouts"][:, -1].tolist(), env_steps=res["env_steps"][:, -1].tolist(),
            eval_curve=res["eval_return"].tolist(), stamp=stamp)
        write_text(json_path, json.dumps(record))
        s = tested.summary()
        print(f"{run.label:28s} calm {calm_means.mean():9.0f}  test winds {s['mean']:9.0f} +- "
              f"{s['sd_over_seeds']:6.0f}  crashes {s['crashes']}/{s['flights']}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    write_page(out, runs, record, test)


def write_page(out: Path, runs, record: dict, test: dict) -> None:
    variants = record["variants"]
    names = [r.name for r in runs if r.name in variants]
    b = record["baseline"]
    rows = []
    for name in names:
        v = variants[name]
        s, w = v["summary"], v["summary"]["worst_model"]
        rows.append(f"| {v['label']} | {v['trained_on']} | {v['calm']['mean']:.0f} +- "
                    f"{v['calm']['sd']:.0f} ({v['calm']['crashes']}/{v['calm']['flights']} "
                    f"crashed) | {s['mean']:.0f} +- {s['sd_over_seeds']:.0f} | "
                    f"{w['mean']:.0f} at ({w['wind_north']:+.1f}, {w['wind_east']:+.1f}) | "
                    f"{s['crashes']}/{s['flights']} | {s['models_with_crashes']} | "
                    f"{np.mean(v['env_steps']) / 1e6:.1f}M | {v['wall_s']:.0f} s | "
                    f"{growth(v['theta'], runs[0].theta0):.1f}x |")
    verdicts = []
    if {"power_calm", "power_winds"} <= set(variants):
        c, r = variants["power_calm"], variants["power_winds"]
        wins = int(np.sum(np.array(r["by_model"]) > np.array(c["by_model"])))
        ok = r["summary"]["crashes"] == 0 and r["summary"]["mean"] > c["summary"]["mean"]
        verdicts.append(
            f"- **Target (randomised PoWER crashes on none of the 100 test winds and beats "
            f"calm-air PoWER there): {'met' if ok else 'not met'}.** PoWER on the training "
            f"winds: {r['summary']['crashes']} of {r['summary']['flights']} flights crashed, "
            f"mean score per flight {r['summary']['mean']:.0f}; calm-air PoWER: "
            f"{c['summary']['crashes']} crashed, {c['summary']['mean']:.0f}. The randomised "
            f"controller scores better on {wins} of {len(r['by_model'])} winds (mean over "
            "seeds, same flights).")
    for method, calm_name, wind_name in (("MCEM", "mcem_calm", "mcem_winds"),
                                         ("CMA-ES", "cmaes_calm", "cmaes_winds"),
                                         ("PoWER (whole range)", "power_calm", "power_range")):
        if {calm_name, wind_name} <= set(variants):
            c, r = variants[calm_name]["summary"], variants[wind_name]["summary"]
            better = "better" if r["mean"] > c["mean"] else "worse"
            verdicts.append(f"- {method}: randomised {r['mean']:.0f} ({r['crashes']} crashed) "
                            f"against calm-air {c['mean']:.0f} ({c['crashes']} crashed) on the "
                            f"test winds: randomisation is {better}.")
    verdicts += scenario_verdicts(variants)
    stamps = sorted({variants[n]["stamp"] for n in names})
    lines = [
        "# The generalized helicopter: held-out winds (generated)", "",
        "Made by " + "; ".join(stamps) + ". Config `configs/helicopter_generalized.toml`; "
        "training winds `configs/winds/helicopter_train.csv` (10), test winds "
        "`configs/winds/helicopter_test.csv` (100), both drawn once in the competition's range "
        "(each component uniform in [-5, 5] m/s) and kept in the repository.", "",
        "Score = the competition return of one deterministic 6000-step flight (its summed cost "
        "negated, the crash penalty included). 'Test winds' is the mean score per flight over "
        "the 100 test winds, one flight each per seed (mean +- sd over seeds of each seed's "
        "mean); the worst wind is the one with the lowest mean over seeds. Every controller "
        "flies the same gusts (one key). Calm air: 10 flights at zero wind. Evaluation during "
        "training is in calm air; the training winds enter only the rollouts learned from.", "",
        f"Weak baseline (the start of every run): {b['mean']:.0f} on the test winds, "
        f"{b['crashes']}/{b['flights']} crashed, worst wind {b['worst_model']['mean']:.0f}.", "",
        "| variant | trained on | calm air | test winds (mean +- sd over seeds) | worst wind "
        "(N, E) | crashed flights | winds with a crash | env steps per seed | training wall | "
        "gains grown |", "|---|---|---|---|---|---|---|---|---|---|", *rows, "", *verdicts, "",
        "'Gains grown': the median over the 12 weights of |learned / baseline| (mean over "
        "seeds of the learned weights). A fixed linear controller cannot sense the wind; a "
        "stiffer one holds the hover closer against it, and that is what the column shows "
        "the best test-wind scores to have.", "",
        "Mean score per test wind, a panel per variant (red x: a flight crashed there): "
        "![test winds](img/generalized_test.png)", "",
        "Learning curves (calm-air evaluation): ![curves](img/generalized.png)", ""]
    write_text(out / "generalized_results.md", "\n".join(lines))
    test_set([(variants[n]["label"], test, np.array([[m] for m in variants[n]["by_model"]]).T,
               np.array([m["crashes"] > 0 for m in variants[n]["per_model"]])) for n in names],
             out / "img" / "generalized_test.png",
             title="generalized helicopter: mean score per flight on 100 held-out winds")
    curves([(variants[n]["label"], np.array(variants[n]["eval_curve"])) for n in names],
           out / "img" / "generalized.png")
    print(f"wrote {out / 'generalized_results.md'}")


CALM = ("power_calm", "mcem_calm", "cmaes_calm")
# per method, its wind-trained variants with shared scenarios (issue 46)
SHARED = {"PoWER": ("power_scenarios", "power_cvar", "power_scenarios_long",
                    "power_fixed_range"),
          "MCEM": ("mcem_scenarios", "mcem_cvar", "mcem_scenarios_long"),
          "CMA-ES": ("cmaes_scenarios", "cmaes_cvar", "cmaes_range_scenarios", "cmaes_range_cvar",
                     "cmaes_fixed", "cmaes_fixed_cvar", "cmaes_fixed_range")}


def method_of(name: str) -> str:
    """A variant's method prefix: ``cmaes_range_cvar`` -> ``cmaes``."""
    return name.split("_")[0]


def scenario_verdicts(variants: dict) -> list[str]:
    """Issue 46's target, computed: each method's best wind-trained variant with shared
    scenarios beats the best calm-trained controller on the mean over the test winds with 0
    crashed flights, and its worst wind is above that controller's worst wind."""
    calm = [n for n in CALM if n in variants]
    if not calm:
        return []
    best = max(calm, key=lambda n: variants[n]["summary"]["mean"])
    b = variants[best]["summary"]
    out = [f"- **Target (each method trained on the winds with shared scenarios beats the best "
           f"calm-trained controller, {variants[best]['label']}: {b['mean']:.0f} over the test "
           f"winds, worst wind {b['worst_model']['mean']:.0f}, with 0 crashed flights)**:"]
    for method, names in SHARED.items():
        have = [n for n in names if n in variants]
        if not have:
            continue
        n = max(have, key=lambda k: variants[k]["summary"]["mean"])
        r = variants[n]["summary"]
        ok = (r["mean"] > b["mean"] and r["crashes"] == 0
              and r["worst_model"]["mean"] > b["worst_model"]["mean"])
        out.append(f"  - {method}: {'met' if ok else 'not met'}. Its best, "
                   f"{variants[n]['label']}: {r['mean']:.0f} ({r['mean'] - b['mean']:+.0f}), "
                   f"worst wind {r['worst_model']['mean']:.0f} "
                   f"({r['worst_model']['mean'] - b['worst_model']['mean']:+.0f}), "
                   f"{r['crashes']} crashed; per seed "
                   + ", ".join(f"{x:.0f}" for x in variants[n]["per_seed_mean"])
                   + "; a model per rollout gave "
                   + ", ".join(f"{variants[k]['summary']['mean']:.0f}"
                               for k in (f"{method_of(n)}_winds",) if k in variants) + ".")
        if len(have) > 1:
            out.append("    Tried: " + "; ".join(
                f"{variants[k]['label']} {variants[k]['summary']['mean']:.0f} "
                f"({variants[k]['summary']['mean'] - b['mean']:+.0f}, "
                f"{variants[k]['summary']['crashes']} crashed)" for k in have) + ".")
    return out


def growth(thetas, theta0) -> float:
    """How far a variant's gains grew from the baseline: the median over weights of
    ``|mean over seeds of theta / theta0|`` (weights of the baseline at 0 left out)."""
    theta0 = np.asarray(theta0, float)
    keep = np.abs(theta0) > 1e-9
    return float(np.median(np.abs(np.mean(thetas, axis=0)[keep] / theta0[keep])))


def curves(items, path):
    """Calm-air return against iterations, mean and one sd over seeds (a symlog axis: the
    methods' scales differ by orders of magnitude)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, y in items:
        it = np.arange(y.shape[1])
        ax.plot(it, y.mean(0), label=label)
        ax.fill_between(it, y.mean(0) - y.std(0), y.mean(0) + y.std(0), alpha=0.2)
    ax.set_xlabel("iteration")
    ax.set_ylabel("calm-air return of a 6000-step flight")
    ax.set_yscale("symlog")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
