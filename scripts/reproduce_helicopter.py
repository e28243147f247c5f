"""Learn the helicopter's controllers and fly them: thesis figs 3.11-3.12, the tuned set-up, wind.

    python scripts/reproduce_helicopter.py [--seeds 5] [--flights 100] [--out docs]
                                           [--only fig3_11 fig3_12 helicopter helicopter_wind]

For each config, every variant is trained over ``--seeds`` seeds from the weak
baseline (variants that differ only in traced values, such as the winds, as one
compiled program: :func:`mcem_jax.training.loop.train_grouped`); the learning curves (competition return of 10 flights of 6000
steps, each iteration) go to ``OUT/img/<config>.png``. Then the baseline and
every seed's final controller fly ``--flights`` deterministic 6000-step
flights in the variant's own wind, and ``OUT/helicopter_results.md`` gets the
mean score per flight (mean +- sd over seeds), the worst flight, the crashes
and the change in cost against the baseline. ``OUT/img/helicopter_flight.png``
shows one flight of the baseline and of the tuned MCEM controller. With
``--only`` the other configs' tables already in ``OUT/helicopter_results.json``
are kept (each section says the commit and command that made it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from compare_locomotion import scale_free_lines
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.evaluation import flight_record, flights
from mcem_jax.experiments.plots import flight, learning_curves
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train_grouped

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ["fig3_11", "fig3_12", "helicopter", "helicopter_wind", "helicopter_kl"]
# issue 45's checks on the tuned set-up: helicopter_kl's rows against helicopter's tuned ones
KL_ROWS = {"power": "power_kl", "mcem": "mcem_kl"}


def fly(run, theta, n, seed=12345):
    env_params = jax.tree.map(jnp.asarray, run.hparams.env)
    f = jax.jit(lambda th: flights(run.env, run.policy, th, jax.random.key(seed), env_params,
                                   n=n, T=6000))
    return f(jnp.asarray(theta, jnp.result_type(float)))


def trajectory(run, theta, seed=12345):
    return flight_record(run.env, run.policy, theta, jax.random.key(seed),
                         jax.tree.map(jnp.asarray, run.hparams.env), T=6000)


def scale_free(record: dict, docs: Path) -> list[str]:
    """Issue 45's two lines for the tuned set-up (``compare_locomotion.scale_free_lines``):
    ``helicopter_kl``'s rows (the raw cost) against ``helicopter``'s tuned ones, and the best
    of them against CEM tuned on 9 points (``ablations_results.json``), where both are there."""
    kl = [k for k in record if k.startswith("helicopter_kl/")]
    if not kl:
        return []

    def row(key):
        means = [f["mean"] for f in record[key]["learned"]]
        return dict(variant=key.split("/")[1], label=key, final_mean=float(np.mean(means)),
                    final_sd=float(np.std(means)))
    rows = [row(k) for k in (f"helicopter/{t}" for t in KL_ROWS) if k in record]
    rows += [row(k) for k in kl]
    abl = docs / "ablations_results.json"
    cem = (json.loads(abl.read_text())["problems"].get("helicopter", {}).get("tuning", {})
           .get("CEM") if abl.is_file() else None)
    if cem:
        rows.append(dict(variant="cem", label="CEM, tuned on 9 points (ablations)",
                         final_mean=cem["tuned"]["final_mean"], final_sd=cem["tuned"]["final_sd"]))
    return [x for line in scale_free_lines(rows, KL_ROWS, ("cem",), "mean score per flight")
            for x in (line, "")]


def main():
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--flights", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--only", nargs="*", default=CONFIGS)
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    commit = git_commit()
    stamp = (f"`python scripts/reproduce_helicopter.py --seeds {args.seeds} --flights "
             f"{args.flights}` at commit `{commit}` on {time.strftime('%Y-%m-%d')} "
             f"({machine()})")
    head = ["# Helicopter hovering: measured results", "",
            "Score = the competition return of one 6000-step flight (minus its summed cost, crash "
            "penalty included), averaged over the flights of each controller (deterministic, "
            "gusts on). Learned: mean +- sd over seeds of that average; worst: the worst single "
            "flight of any seed; cost change against the baseline in the same wind.", ""]
    json_path = out / "helicopter_results.json"
    old = json.loads(json_path.read_text()) if json_path.is_file() else {}
    sections = old.get("sections", {})
    record, shown = old.get("runs", {}), []
    for stem in args.only:
        runs = load_runs(ROOT / "configs" / f"{stem}.toml", [f"train.seeds={args.seeds}"])
        curves, rows = [], []
        t0 = time.perf_counter()
        # variants that differ only in traced values (the winds) share one compiled program
        results, programs = train_grouped(runs, progress=False)
        print(f"{stem}: {len(runs)} variants as {programs} compiled program(s), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        for run, res in zip(runs, results):
            t0 = time.perf_counter()
            curves.append((run.label, res))
            base = fly(run, run.theta0, args.flights)
            b = base.summary()
            learned = [fly(run, th, args.flights) for th in res["theta"][:, -1]]
            ls = [f.summary() for f in learned]
            means = np.array([s["mean"] for s in ls])
            crashes = sum(s["crashes"] for s in ls)
            worst = min(s["worst"] for s in ls)
            change = 100 * (means.mean() / b["mean"] - 1)      # both negative: % change in cost
            rows.append(f"| {run.label} | {b['mean']:.0f} (worst {b['worst']:.0f}, {b['crashes']} "
                        f"crashed) | {means.mean():.0f} +- {means.std():.0f} | {means.max():.0f} | "
                        f"{worst:.0f} | {crashes}/{len(ls) * args.flights} | {change:+.0f}% |")
            record[f"{stem}/{run.name}"] = dict(
                baseline=b, learned=ls, theta=res["theta"][:, -1].tolist(),
                eval_mean=res["eval_return"].mean(0).tolist(), cost_change_pct=change,
                rollouts=res["rollouts"][:, -1].tolist(), env_steps=res["env_steps"][:, -1].tolist())
            print(f"{stem:16s} {run.label:22s} baseline {b['mean']:9.0f}  learned "
                  f"{means.mean():9.0f} +- {means.std():5.0f}  crashes {crashes}  cost "
                  f"{change:+.0f}%  (flights {time.perf_counter() - t0:.0f} s)", flush=True)
            if stem == "helicopter" and run.method.name == "mcem" and not shown:
                best = int(np.argmax(means))
                shown = [("weak baseline", trajectory(run, run.theta0)),
                         (f"{run.label}, seed {run.seed + best}",
                          trajectory(run, res["theta"][best, -1]))]
        title = runs[0].resolved["title"]
        learning_curves(curves, out / "img" / f"{stem}.png", title=title,
                        ylabel="competition return of a 6000-step flight")
        sections[stem] = [f"## {title}", "", f"`configs/{stem}.toml`, plot `img/{stem}.png`; "
                          f"{len(runs)} variants trained as {programs} compiled program(s); "
                          f"made by {stamp}.", "",
                  "| variant | baseline | learned (mean +- sd over seeds) | best seed | worst "
                  "flight | crashed flights | cost vs baseline |",
                  "|---|---|---|---|---|---|---|", *rows, ""]
    if shown:
        flight(shown, out / "img" / "helicopter_flight.png",
               title="one 6000-step flight at zero wind: before and after learning")
        sections["flight"] = ["One flight before and after learning: "
                              f"`img/helicopter_flight.png`, made by {stamp}.", ""]
    order = [k for k in CONFIGS + ["flight"] if k in sections]
    lines = head + [line for k in order for line in sections[k]
                    + (scale_free(record, out) if k == "helicopter_kl" else [])]
    write_text(out / "helicopter_results.md", "\n".join(lines))
    write_text(json_path, json.dumps({"sections": sections, "runs": record}))
    print(f"wrote {out / 'helicopter_results.md'}")


if __name__ == "__main__":
    main()
