"""ARS through the engine against brax's own ARS trainer, at the same settings.

    python scripts/compare_brax_ars.py [--seeds 5] [--budget 48000] [--out docs]

Both learn brax's ``inverted_pendulum`` (generalized backend) with the same policy class (a
linear map of the observation, zero at the start: brax's ``ars_networks``), the same number of
directions ``N`` and best directions ``b``, step size ``alpha``, exploration noise ``nu`` and
episode length ``H``, with and without observation normalisation (ARS V1-t and V2-t; Mania,
Guy & Recht 2018, Algorithm 2). brax: ``brax.training.agents.ars.train.train``; the engine:
``algo.name = "ars"`` (``algo.normalize_obs``). Each is scored by its own evaluation (the
deterministic policy's mean return over ``--eval`` episodes) once its training has used
``--budget / 4``, ``/ 2`` and the whole budget of environment steps (steps of episodes that
ended are not counted, by either). The target: the engine's return within the seeds' spread of
brax's at each budget. Writes ``OUT/brax_ars_results.md`` and ``.json`` and
``OUT/img/brax_ars.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
TASK = "inverted_pendulum"


def engine(args, normalize: bool, budgets) -> tuple[np.ndarray, float]:
    """The engine's ARS: ``(return (seeds, budgets), wall s)``, each seed's evaluation at the
    first iteration whose cumulative environment steps reach the budget."""
    per_iteration = 2 * args.directions * args.episode
    # episodes end early while the pole falls: room for episodes of a fifth of H on average
    iterations = 5 * int(np.ceil(budgets[-1] / per_iteration))
    cfg = {"env": {"name": f"brax:{TASK}", "backend": "generalized"},
           "policy": {"name": "linear"},
           "algo": {"name": "ars", "rollouts": 2 * args.directions, "top": args.top,
                    "H": args.episode, "sigma": args.noise, "lr": args.step,
                    "normalize_obs": normalize},
           "train": {"iterations": iterations, "seeds": args.seeds, "seed": 0,
                     "eval_rollouts": args.eval, "eval_steps": args.episode}}
    t0 = time.perf_counter()
    res = train(load_runs(cfg)[0], progress=False)
    wall = time.perf_counter() - t0
    steps, y = res["env_steps"], res["eval_return"]
    short = [b for b in budgets if not np.all(steps[:, -1] >= b)]
    if short:
        raise SystemExit(f"the engine's {iterations} iterations did not use {short} steps on "
                         "every seed: raise the iterations")
    at = [[y[s, int(np.argmax(steps[s] >= b))] for b in budgets] for s in range(args.seeds)]
    return np.asarray(at, float), wall


def brax_ars(args, normalize: bool, budgets) -> tuple[np.ndarray, float]:
    """brax's trainer, one call per seed: its evaluation when ``num_env_steps`` first reaches
    each budget (``num_evals = len(budgets)``, evenly spaced, as our budgets are)."""
    from brax import envs
    from brax.training.agents.ars import train as ars

    out, t0 = [], time.perf_counter()
    for seed in range(args.seeds):
        got = []
        ars.train(envs.get_environment(TASK, backend="generalized"),
                  num_timesteps=int(budgets[-1]), episode_length=args.episode,
                  number_of_directions=args.directions, top_directions=args.top,
                  step_size=args.step, exploration_noise_std=args.noise,
                  num_eval_envs=args.eval, normalize_observations=normalize, seed=seed,
                  num_evals=len(budgets),
                  progress_fn=lambda step, m: got.append(float(m["eval/episode_reward"])))
        out.append(got[-len(budgets):])
    return np.asarray(out, float), time.perf_counter() - t0


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--budget", type=int, default=48000, help="environment steps")
    ap.add_argument("--directions", type=int, default=8, help="N")
    ap.add_argument("--top", type=int, default=4, help="b")
    ap.add_argument("--step", type=float, default=0.02, help="alpha")
    ap.add_argument("--noise", type=float, default=0.05, help="nu")
    ap.add_argument("--episode", type=int, default=200, help="H")
    ap.add_argument("--eval", type=int, default=16, help="evaluation episodes")
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--reuse-brax", action="store_true",
                    help="take brax's side from OUT/brax_ars_results.json (same settings) "
                         "and rerun only the engine's")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite the page from OUT/brax_ars_results.json")
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    if args.page_only:
        write_page(json.loads((out / "brax_ars_results.json").read_text()), out)
        return
    budgets = [args.budget // 4, args.budget // 2, args.budget]
    rows = []
    settings = {k: v for k, v in vars(args).items()
                if k not in ("out", "reuse_brax", "page_only")}
    before = (json.loads((out / "brax_ars_results.json").read_text())
              if args.reuse_brax and (out / "brax_ars_results.json").is_file() else None)
    if before is not None and before["settings"] != settings | {"out": None}:
        raise SystemExit("--reuse-brax: the saved brax side was run with other settings")
    for normalize in (False, True):
        ours, ours_s = engine(args, normalize, budgets)
        version = "V2-t" if normalize else "V1-t"
        if before is not None:          # brax's side as measured before (same settings)
            kept = [r for r in before["rows"] if r["version"] == version]
            theirs = np.array([r["brax"] for r in kept]).T
            theirs_s = kept[-1]["brax_wall_s"]
        else:
            theirs, theirs_s = brax_ars(args, normalize, budgets)
        for j, b in enumerate(budgets):
            a, t = ours[:, j], theirs[:, j]
            spread = max(a.std(), t.std())
            rows.append(dict(version="V2-t" if normalize else "V1-t", budget=b,
                             engine_mean=float(a.mean()), engine_sd=float(a.std()),
                             brax_mean=float(t.mean()), brax_sd=float(t.std()),
                             within=bool(abs(a.mean() - t.mean()) <= spread + 1e-9),
                             engine=a.tolist(), brax=t.tolist()))
        rows[-1].update(engine_wall_s=ours_s, brax_wall_s=theirs_s)
        print(rows[-1], flush=True)
    command = (f"python scripts/compare_brax_ars.py --seeds {args.seeds} --budget {args.budget}"
               f" --directions {args.directions} --top {args.top} --step {args.step} "
               f"--noise {args.noise} --episode {args.episode} --eval {args.eval}")
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=command, task=TASK, settings=settings | {"out": None},
                  brax_reused=bool(before is not None),
                  rows=rows, met=all(r["within"] for r in rows))
    write_text(out / "brax_ars_results.json", json.dumps(report, indent=1))
    write_page(report, out)


def write_page(report: dict, out: Path) -> None:
    """``OUT/brax_ars_results.md`` and the plot from a report (``--page-only``: the saved
    one)."""
    rows, st, command = report["rows"], report["settings"], report["command"]
    H = st["episode"]
    _plot(rows, out / "img" / "brax_ars.png")
    md = ["# ARS through the engine against brax's ARS trainer", "",
          f"Produced by `{command}` at commit {report['commit']} on {report['machine']}, "
          f"{report['date']}" + (" (brax's side kept from the run before, at the same "
                                 "settings: `--reuse-brax`)" if report.get("brax_reused")
                                 else "") + ".", "",
          f"Task: brax `{TASK}` (generalized backend; reward 1 per step the pole stays up, "
          f"at most {H} a {H}-step episode). Settings shared by both: a "
          f"linear policy from zero, N = {st['directions']} directions, the best b = "
          f"{st['top']}, step size {st['step']}, noise {st['noise']}, episode length "
          f"{H}, {st['eval']} evaluation episodes, {st['seeds']} seeds each. "
          "One difference by design: the engine flies a direction's two antithetic rollouts "
          "with one environment key (brax gives each rollout its own start); the pendulum's "
          "start noise is small.", "",
          "| version | env steps | engine: return (mean +- sd) | brax: return (mean +- sd) "
          f"| seeds at {H}, engine / brax | within the spread |",
          "|---|---|---|---|---|---|"]
    top = lambda v: sum(x >= H for x in v)
    for r in rows:
        md.append(f"| {r['version']} | {r['budget']} | {r['engine_mean']:.1f} +- "
                  f"{r['engine_sd']:.1f} | {r['brax_mean']:.1f} +- {r['brax_sd']:.1f} | "
                  f"{top(r['engine'])} / {top(r['brax'])} | {'yes' if r['within'] else 'no'} |")
    walls = [r for r in rows if "engine_wall_s" in r]
    verdict = ("**Target met** at every budget and version." if report["met"] else
               f"**Target not met** at {sum(not r['within'] for r in rows)} of {len(rows)} "
               "rows: reported as measured.")
    gaps = "; ".join(
        f"{r['version']}: engine - brax = {r['engine_mean'] - r['brax_mean']:+.1f}, seeds "
        f"below {H}: engine {len(r['engine']) - top(r['engine'])} of {len(r['engine'])}, brax "
        f"{len(r['brax']) - top(r['brax'])} of {len(r['brax'])}" for r in walls)
    md += ["", "Within the spread: |engine mean - brax mean| <= the larger of the two sds. "
           + verdict + f" At the whole budget: {gaps}. With {st['seeds']} seeds a seed that "
           "is slow to learn moves a mean by tens of points, so this is agreement within the "
           "seeds' spread, not a measurement of a small difference.", "",
           "Wall time (all seeds, compile included): " + "; ".join(
               f"{r['version']}: engine {r['engine_wall_s']:.0f} s (seeds in one vmapped "
               f"program), brax {r['brax_wall_s']:.0f} s (one call per seed)" for r in walls)
           + ".", "", "![returns at each budget](img/brax_ars.png)", ""]
    write_text(out / "brax_ars_results.md", "\n".join(md))
    print(f"wrote {out}/brax_ars_results.md, .json, img/brax_ars.png")


def _plot(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for ax, version in zip(axes, ("V1-t", "V2-t")):
        got = [r for r in rows if r["version"] == version]
        b = [r["budget"] for r in got]
        for who, style in (("engine", "-o"), ("brax", "--s")):
            m = np.array([r[f"{who}_mean"] for r in got])
            s = np.array([r[f"{who}_sd"] for r in got])
            ax.errorbar(b, m, yerr=s, fmt=style, capsize=3, label=who)
        ax.set_title(f"ARS {version}")
        ax.set_xlabel("environment steps")
        ax.legend()
    axes[0].set_ylabel("evaluation return (mean +- sd over seeds)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
