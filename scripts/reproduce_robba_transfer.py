"""RobBa, analytic to MJX: controllers learned on the nominal analytic model and on models drawn
per rollout, tested on perturbed analytic models, on the MJX robot and on perturbed MJX robots
(issue 32).

    python scripts/reproduce_robba_transfer.py [--seeds 10] [--out docs] [--only VARIANT ...]
    python scripts/reproduce_robba_transfer.py --draw-models FOLDER   # the test models, again

Six trainings over ``--seeds`` seeds from the detuned LQR start: ``configs/robba.toml`` (tuned)
and ``configs/fig3_15.toml`` (the thesis's settings) on the nominal model, and the two variants
of ``configs/robba_randomized.toml`` (the same settings, mechanics, motors and sensors drawn per
rollout), and its two variants with 4 shared models per iteration and a CVaR of 50% over them. Every seed's final controller then flies, with fixed keys
(:func:`mcem_jax.experiments.testset.fly_controllers`):

* the nominal analytic model, 100 episodes;
* the 100 perturbed analytic models of ``configs/robba_models/test.csv``, 10 episodes each.
  They are drawn once (seed 2010) from ranges 1.5 times as wide about the nominal values as the
  training ranges, and kept in the repository;
* the MJX robot (``envs/robba_mjx.py``, an independent model with a wheel-floor contact),
  nominal, 100 episodes;
* the MJX robot at the first 20 of those perturbed models, 5 episodes each.

The start (LQR x 0.65) and the LQR controller fly the same. ``OUT/robba_transfer_results.md``
gets the falls and returns per controller with the verdicts on the issue's targets (computed),
``OUT/img/robba_transfer.png`` the mean return per perturbed analytic model.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from provenance import git_commit, machine

from mcem_jax.core.randomize import nominal, read_models
from mcem_jax.envs.robba import lqr_gains
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.plots import test_set
from mcem_jax.experiments.testset import fly_controllers, on_env
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
MODELS = CONFIGS / "robba_models" / "test.csv"
WIDEN = 1.5            # the test ranges about the nominal value, as multiples of the training's
SEED = 31415           # the test episodes' key
T = 200                # 4 s at 50 Hz
MJX_MODELS = 20        # the perturbed MJX robots: the first 20 test models


def test_ranges(run) -> dict[str, tuple[float, float]]:
    """Each randomised parameter's test range: the training range about the nominal value
    widened :data:`WIDEN` times (kept positive)."""
    p = nominal(run.hparams.env)
    out = {}
    for name, d in sorted(run.hparams.env.dists.items()):
        lo, hi, c = float(d.a), float(d.b), float(getattr(p, name))
        out[name] = (max(c - WIDEN * (c - lo), 0.1 * lo), c + WIDEN * (hi - c))
    return out


def draw_models(path: Path, n: int = 100, seed: int = 2010) -> None:
    """The perturbed analytic models: each parameter uniform in its test range."""
    run = load_runs(CONFIGS / "robba_randomized.toml")[0]
    ranges = test_ranges(run)
    rng = np.random.default_rng(seed)
    cols = {name: rng.uniform(lo, hi, n) for name, (lo, hi) in ranges.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {n} perturbed RobBa models for testing, drawn once: each parameter uniform in "
             f"its training range of", f"# configs/robba_randomized.toml widened {WIDEN}x "
             f"about the nominal value (numpy.random.default_rng({seed})). Kept as drawn.",
             "# ranges: " + "; ".join(f"{k} [{lo:.4g}, {hi:.4g}]" for k, (lo, hi) in
                                      ranges.items()),
             ",".join(cols)]
    lines += [",".join(f"{cols[k][i]:.6g}" for k in cols) for i in range(n)]
    path.write_text("\n".join(lines) + "\n")


def tests(run, mjx_run, thetas, models) -> dict:
    """Every test of one set of controllers ``{seed: theta}``."""
    one = {"body_mass": np.array([float(nominal(run.hparams.env).body_mass)])}
    mjx_models = {k: v[:MJX_MODELS] for k, v in models.items()}
    out = {}
    for name, r, table, episodes in (("analytic", run, one, 100),
                                     ("perturbed", run, models, 10),
                                     ("mjx", mjx_run, one, 100),
                                     ("mjx_perturbed", mjx_run, mjx_models, 5)):
        t0 = time.perf_counter()
        got = fly_controllers(r, thetas, table, episodes=episodes, steps=T, seed=SEED)
        s = got.summary()
        out[name] = dict(falls=s["crashes"], episodes=s["flights"], mean=s["mean"],
                         sd_over_seeds=s["sd_over_seeds"], worst_model=s["worst_model"],
                         models_with_falls=s["models_with_crashes"],
                         falls_per_seed=got.crashed.sum(axis=(1, 2)).tolist(),
                         by_model=got.score.mean(axis=(0, 2)).tolist(),
                         fell_on_model=got.crashed.any(axis=(0, 2)).tolist(),
                         seconds=time.perf_counter() - t0)
    return out


def main():
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--set", action="append", default=[], help="a config override (testing)")
    ap.add_argument("--draw-models", metavar="CSV", help="write the test models and stop")
    ap.add_argument("--only", nargs="*", help="variants of robba_randomized.toml to (re)train; "
                    "the other rows are kept from OUT/robba_transfer_results.json")
    args = ap.parse_args()
    if args.draw_models:
        draw_models(Path(args.draw_models))
        return
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    sets = [f"train.seeds={args.seeds}", *args.set]
    trained = [(load_runs(CONFIGS / "robba.toml", sets)[0], "robba.toml", "nominal"),
               (load_runs(CONFIGS / "fig3_15.toml", sets)[0], "fig3_15.toml", "nominal")]
    trained += [(r, "robba_randomized.toml", "shared models, CVaR" if "cvar" in r.name
                 else "randomised") for r in load_runs(CONFIGS / "robba_randomized.toml", sets)]
    models = read_models(MODELS, trained[0][0].env, nominal(trained[0][0].hparams.env))
    stamp = (f"`python scripts/reproduce_robba_transfer.py --seeds {args.seeds}"
             f"{''.join(' --set ' + s for s in args.set)}` at commit `{git_commit()}` on "
             f"{time.strftime('%Y-%m-%d')} ({machine()})")
    record = {"stamp": stamp, "rows": []}
    json_path = out / "robba_transfer_results.json"
    if args.only is not None:           # keep the rows not retrained, with their own stamp
        old = json.loads(json_path.read_text())
        record["rows"] = [dict(r, stamp=r.get("stamp", old["stamp"])) for r in old["rows"]
                          if r.get("variant") not in args.only]
        trained = [t for t in trained if t[1] == "robba_randomized.toml"
                   and t[0].name in args.only]

    def on_mjx(config, run):
        """``run`` (a variant of ``config``) on the MJX robot, its other settings kept."""
        return next(r for r in load_runs(CONFIGS / config, sets + on_env("robba_mjx"))
                    if r.name == run.name)

    start = load_runs(CONFIGS / "robba.toml", sets)[0]
    for label, theta in (("start: LQR x 0.65", start.theta0), ("LQR", lqr_gains())):
        if args.only is not None:
            break
        got = tests(start, on_mjx("robba.toml", start), {0: np.asarray(theta, float)}, models)
        record["rows"].append(dict(label=label, trained_on="(not learned)", tests=got))
        print(f"{label:44s} {summary(got)}", flush=True)
    for run, config, kind in trained:
        t0 = time.perf_counter()
        res = train(run, progress=False)
        thetas = {run.seed + s: th for s, th in enumerate(res["theta"][:, -1])}
        got = tests(run, on_mjx(config, run), thetas, models)
        label = {"robba.toml": "tuned (gamma 0.99, delta 0.999), nominal",
                 "fig3_15.toml": "fig 3.15 (gamma 0.95, delta 0.99), nominal"}.get(config,
                                                                                  run.label)
        record["rows"].append(dict(label=label, trained_on=kind, config=config,
                                   variant=run.name, tests=got, train_s=float(res["wall_s"]),
                                   theta=res["theta"][:, -1].tolist(), stamp=stamp,
                                   train_s_total=time.perf_counter() - t0))
        print(f"{label:44s} {summary(got)} ({time.perf_counter() - t0:.0f} s)", flush=True)
        json_path.write_text(json.dumps(record))
    write_page(out, record, models)


def summary(got: dict) -> str:
    return "  ".join(f"{k} {v['falls']}/{v['episodes']} falls, {v['mean']:.0f}"
                     for k, v in got.items())


def write_page(out: Path, record: dict, models: dict) -> None:
    rows = []
    for r in record["rows"]:
        t = r["tests"]
        cell = lambda k: (f"{t[k]['falls']}/{t[k]['episodes']} ({t[k]['mean']:.0f}"
                          + (f" +- {t[k]['sd_over_seeds']:.0f})" if r["trained_on"] != "(not "
                             "learned)" else ")"))
        rows.append(f"| {r['label']} | {r['trained_on']} | {cell('analytic')} | "
                    f"{cell('perturbed')} | {t['perturbed']['models_with_falls']} | "
                    f"{cell('mjx')} | {cell('mjx_perturbed')} |")
    by = {(r.get("config"), r.get("variant")): r for r in record["rows"]}
    verdicts = []
    pairs = (("tuned", ("robba.toml", "main"), ("robba_randomized.toml", "tuned")),
             ("fig 3.15", ("fig3_15.toml", "main"), ("robba_randomized.toml", "fig3_15")))
    for name, nom_key, rnd_key in pairs:
        if nom_key not in by or rnd_key not in by:
            continue
        n, r = by[nom_key]["tests"], by[rnd_key]["tests"]
        pct = 100 * r["perturbed"]["falls"] / r["perturbed"]["episodes"]
        ok = r["mjx"]["falls"] == 0 and pct <= 1.0
        verdicts.append(
            f"- **{name}, randomised: {'met' if ok else 'not met'}** (target: 0 falls on the "
            f"MJX robot, at most 1% on the perturbed analytic models). MJX: "
            f"{r['mjx']['falls']}/{r['mjx']['episodes']} falls; perturbed analytic: "
            f"{r['perturbed']['falls']}/{r['perturbed']['episodes']} ({pct:.2f}%); perturbed "
            f"MJX: {r['mjx_perturbed']['falls']}/{r['mjx_perturbed']['episodes']}. Trained on "
            f"the nominal model: MJX {n['mjx']['falls']}, perturbed analytic "
            f"{n['perturbed']['falls']} "
            f"({100 * n['perturbed']['falls'] / n['perturbed']['episodes']:.2f}%), perturbed "
            f"MJX {n['mjx_perturbed']['falls']}; mean return on the perturbed models "
            f"{r['perturbed']['mean']:.0f} randomised against {n['perturbed']['mean']:.0f} "
            "nominal.")
    for name, rnd_key, shared_key in (
            ("tuned", ("robba_randomized.toml", "tuned"), ("robba_randomized.toml", "tuned_cvar")),
            ("fig 3.15", ("robba_randomized.toml", "fig3_15"),
             ("robba_randomized.toml", "fig3_15_cvar"))):
        if rnd_key not in by or shared_key not in by:
            continue
        r, c = by[rnd_key]["tests"], by[shared_key]["tests"]
        frac = lambda t, k: t[k]["falls"] / t[k]["episodes"]
        both = lambda k: (f"{c[k]['falls']}/{c[k]['episodes']} against "
                          f"{r[k]['falls']}/{r[k]['episodes']}")
        verdicts.append(
            f"- **{name}, shared models and CVaR against a model per rollout**: MJX "
            f"{both('mjx')} falls; perturbed analytic {both('perturbed')}; perturbed MJX "
            f"{both('mjx_perturbed')}: "
            + ("a smaller fraction of falls on the MJX robot." if frac(c, "mjx") < frac(r, "mjx")
               else "not a smaller fraction of falls on the MJX robot."))
    stamps = sorted({r["stamp"] for r in record["rows"] if r.get("stamp")} - {record["stamp"]})
    if stamps:
        record = dict(record, stamp="; ".join([record["stamp"], *stamps]))
    ranges = "; ".join(f"`{k}` [{min(v):.4g}, {max(v):.4g}]" for k, v in models.items())
    lines = [
        "# RobBa, analytic to MJX: perturbed and held-out models (generated)", "",
        f"Made by {record['stamp']}. Training ranges: `configs/robba_randomized.toml` (argued "
        "in [robba.md](robba.md#models-drawn-per-rollout)); test models: "
        "`configs/robba_models/test.csv`, 100 models drawn once with each parameter uniform in "
        f"its training range widened {WIDEN}x about the nominal value (spanned: {ranges}).", "",
        f"Each cell: falls / episodes (mean return per episode, +- sd over seeds; at most 400). "
        f"Episodes of {T} steps (4 s) with the pulse, deterministic controllers, one key for "
        "all. Nominal: 100 episodes per seed. Perturbed analytic: the 100 models x 10 episodes "
        f"per seed. MJX: the MJX robot (envs/robba_mjx.py), 100 episodes per seed. Perturbed "
        f"MJX: the first {MJX_MODELS} test models on the MJX robot, 5 episodes each per seed.",
        "", "| controller | trained on | nominal analytic | 100 perturbed analytic | models "
        "with a fall | MJX | perturbed MJX |", "|---|---|---|---|---|---|---|", *rows, "",
        *verdicts, "",
        "Mean return per perturbed analytic model (red x: a fall there): "
        "![perturbed](img/robba_transfer.png)", ""]
    (out / "robba_transfer_results.md").write_text("\n".join(lines))
    learned = [r for r in record["rows"] if r["trained_on"] != "(not learned)"]
    test_set([(r["label"], models, np.array([r["tests"]["perturbed"]["by_model"]]),
               np.array(r["tests"]["perturbed"]["fell_on_model"])) for r in learned],
             out / "img" / "robba_transfer.png",
             title="RobBa: mean return per perturbed analytic model (mean over seeds)")
    print(f"wrote {out / 'robba_transfer_results.md'}")


if __name__ == "__main__":
    main()
