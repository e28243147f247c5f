"""RobBa (thesis fig 3.15): learn the balance controller with MCEM and rollout reuse, then test it.

    python scripts/reproduce_robba.py [--seeds 10] [--out docs]

Trains ``configs/fig3_15.toml`` (thesis settings) and ``configs/robba.toml`` (tuned) on the
analytic model over ``--seeds`` seeds, then flies the tuned run's controllers on the MJX
robot too (20 episodes each). It evaluates the start (the detuned LQR controller),
the LQR controller itself, and every seed's final controller in 100 episodes of 200 steps
with the pulse. Each episode reports whether the robot fell and the largest |tilt| over its
last 2 s (steps 100-199, after the recovery). Writes ``OUT/robba_results.md`` and ``.json``,
``OUT/img/robba_curves.png`` (mean and sd over seeds) and ``OUT/img/robba_before_after.png``
(tilt, position and voltage after the pulse, before and after learning, the same episode).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from provenance import git_commit, machine

from mcem_jax.envs.robba import DETUNE, lqr_gains, record
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.evaluation import flights
from mcem_jax.experiments.plots import _save, learning_curves, plt
from mcem_jax.experiments.registry import get_env, get_policy
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
TILT_BOUND = 0.1        # rad: "balanced" is |tilt| below this for the last 2 s
EVAL = 100              # evaluation episodes per controller
MJX_EVAL = 20           # on the MJX robot (slower)
record_jit = jax.jit(record, static_argnums=3)


def check(theta, params, seed: int = 1000) -> dict:
    rec = record_jit(jnp.asarray(theta, jnp.float32),
                     jax.random.split(jax.random.key(seed), EVAL), params, 200)
    fallen = np.asarray(rec["fallen"][:, -1])
    late = np.abs(np.asarray(rec["tilt"][:, 100:])).max(1)
    return dict(falls=int(fallen.sum()), balanced=int(np.sum(~fallen & (late < TILT_BOUND))),
                late_tilt_median=float(np.median(late)), late_tilt_max=float(late.max()),
                return_mean=float(np.asarray(rec["reward"]).sum(1).mean()))


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=f"python scripts/reproduce_robba.py --seeds {args.seeds}",
                  tilt_bound=TILT_BOUND, episodes=EVAL, configs={})
    curves, learned = [], {}
    params = None
    for stem in ("fig3_15", "robba"):
        run = load_runs(ROOT / "configs" / f"{stem}.toml", [f"train.seeds={args.seeds}"])[0]
        params = run.hparams.env
        res = train(run, progress=False)
        curves.append((f"{stem}: {run.resolved['title'].split(':')[0]} "
                       f"(gamma {run.hparams.gamma}, delta {run.hparams.delta})", res))
        finals = res["theta"][:, -1]
        per_seed = [check(th, params) for th in finals]
        at_10 = [check(th, params)["falls"] for th in res["theta"][:, min(10, run.iterations)]]
        y = res["eval_return"]
        report["configs"][stem] = dict(
            start_return=float(y[:, 0].mean()), final_return_mean=float(y[:, -1].mean()),
            final_return_sd=float(y[:, -1].std()), iterations=run.iterations,
            seeds_without_fall=int(sum(c["falls"] == 0 for c in per_seed)),
            seeds_all_balanced=int(sum(c["balanced"] == EVAL for c in per_seed)),
            falls_total=int(sum(c["falls"] for c in per_seed)),
            late_tilt_max=float(max(c["late_tilt_max"] for c in per_seed)),
            per_seed=per_seed, theta_mean=finals.mean(0).tolist(), wall_s=res["wall_s"],
            falls_at_iteration_10=at_10)
        learned[stem] = finals
        print(f"{stem}: return {y[:, 0].mean():.1f} -> {y[:, -1].mean():.1f} +- "
              f"{y[:, -1].std():.1f}; seeds without a fall in {EVAL}: "
              f"{report['configs'][stem]['seeds_without_fall']}/{len(per_seed)}", flush=True)
    lqr = lqr_gains()
    report["start"] = check(DETUNE * lqr, params)
    report["lqr"] = check(lqr, params)
    print(f"start {report['start']}\nlqr {report['lqr']}")
    # the same controllers on the MJX robot (envs/robba_mjx.py): falls in MJX_EVAL episodes each
    mjx = get_env("robba_mjx")
    fly = jax.jit(jax.vmap(lambda th, k: flights(mjx, get_policy(mjx), th, k, mjx.params_type(),
                                                 n=MJX_EVAL, T=200)))
    thetas = np.concatenate([learned["robba"], [DETUNE * lqr, lqr]]).astype(np.float32)
    fl = fly(jnp.asarray(thetas), jax.random.split(jax.random.key(2000), len(thetas)))
    crashes = np.asarray(fl.crashed).sum(1)
    scores = np.asarray(fl.score).mean(1)
    report["mjx"] = dict(episodes=MJX_EVAL, learned_falls=crashes[:-2].tolist(),
                         learned_return=scores[:-2].tolist(), start_falls=int(crashes[-2]),
                         start_return=float(scores[-2]), lqr_falls=int(crashes[-1]),
                         lqr_return=float(scores[-1]))
    print(f"mjx: {report['mjx']}")
    report["wall_s"] = time.perf_counter() - t0
    (out / "robba_results.json").write_text(json.dumps(report, indent=1))
    learning_curves(curves, out / "img" / "robba_curves.png",
                    title="RobBa: MCEM with rollout reuse, mean and sd over seeds",
                    ylabel="return of the deterministic policy (5 episodes)")
    # the learned controller shown: the seed of median return in its 100 test episodes
    returns = [c["return_mean"] for c in report["configs"]["robba"]["per_seed"]]
    shown = int(np.argsort(returns)[len(returns) // 2])
    report["before_after_seed"] = shown
    before_after(DETUNE * lqr, learned["robba"][shown], params,
                 out / "img" / "robba_before_after.png")
    write_markdown(report, out / "robba_results.md")
    print(f"wrote {out / 'robba_results.md'} in {report['wall_s']:.0f} s")


def before_after(start, learned, params, path: Path) -> None:
    keys = jax.random.split(jax.random.key(7), 8)
    recs = {name: record_jit(jnp.asarray(th, jnp.float32), keys, params, 200)
            for name, th in (("before (detuned LQR)", start),
                             ("after learning (the median seed)", learned))}
    # the first of the 8 episodes in which the start falls, so the difference shows
    fell = np.asarray(recs["before (detuned LQR)"]["fallen"][:, -1])
    i = int(np.argmax(fell)) if fell.any() else 0
    t = np.arange(200) * 0.02
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for name, rec in recs.items():
        for ax, key, unit in zip(axes, ("tilt", "position", "voltage"), ("rad", "m", "V")):
            y = np.asarray(rec[key][i])
            stop = np.asarray(rec["fallen"][i])
            y = np.where(np.concatenate([[False], stop[:-1]]), np.nan, y)
            ax.plot(t, y, label=name)
            ax.set_ylabel(f"{key} ({unit})")
    for ax in axes:
        ax.axvspan(params.kick_step * 0.02, (params.kick_step + params.kick_steps) * 0.02,
                   color="0.85", lw=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time (s); grey: the voltage pulse")
    _save(fig, path, "RobBa after the pulse, one episode (lines stop at a fall)")


def write_markdown(report, path: Path) -> None:
    s, l = report["start"], report["lqr"]
    lines = ["# RobBa results (generated)", "",
             f"`{report['command']}`; commit {report['commit']}, {report['machine']}, "
             f"{report['date']}, {report['wall_s']:.0f} s. Each controller: {EVAL} episodes of "
             f"200 steps (4 s) with the pulse; 'balanced': no fall and |tilt| < "
             f"{TILT_BOUND} rad over the last 2 s.", "",
             "| controller | falls in 100 | balanced in 100 | median / max late |tilt| (rad) | "
             "return |", "|---|---|---|---|---|",
             f"| start: LQR x {DETUNE} | {s['falls']} | {s['balanced']} | "
             f"{s['late_tilt_median']:.3f} / {s['late_tilt_max']:.3f} | {s['return_mean']:.1f} |",
             f"| LQR | {l['falls']} | {l['balanced']} | {l['late_tilt_median']:.3f} / "
             f"{l['late_tilt_max']:.3f} | {l['return_mean']:.1f} |", ""]
    mj = report["mjx"]
    lines += [f"On the MJX robot ({mj['episodes']} episodes each, pulse included): the start "
              f"falls {mj['start_falls']} times (return {mj['start_return']:.1f}), LQR "
              f"{mj['lqr_falls']} times ({mj['lqr_return']:.1f}); the tuned run's learned "
              f"controllers fall {sum(mj['learned_falls'])} times in all (per seed: "
              + ", ".join(str(f) for f in mj["learned_falls"]) + f"; mean return "
              f"{np.mean(mj['learned_return']):.1f}).", ""]
    for stem, c in report["configs"].items():
        lines += [f"## {stem}", "",
                  f"Return of the deterministic policy (5 episodes) {c['start_return']:.1f} -> "
                  f"{c['final_return_mean']:.1f} +- {c['final_return_sd']:.1f} after "
                  f"{c['iterations']} iterations; seeds with no fall in {EVAL}: "
                  f"{c['seeds_without_fall']}/{len(c['per_seed'])}; seeds balanced in all "
                  f"{EVAL}: {c['seeds_all_balanced']}; falls in all: {c['falls_total']}; largest "
                  f"late |tilt|: {c['late_tilt_max']:.3f} rad. At iteration 10, falls in {EVAL} "
                  f"per seed: {', '.join(str(f) for f in c['falls_at_iteration_10'])}. Mean gains: "
                  + ", ".join(f"{v:.2f}" for v in c["theta_mean"]) + ".", "",
                  "| seed | falls | balanced | median late |tilt| | return |",
                  "|---|---|---|---|---|"]
        for k, r in enumerate(c["per_seed"]):
            lines.append(f"| {k} | {r['falls']} | {r['balanced']} | {r['late_tilt_median']:.3f} "
                         f"| {r['return_mean']:.1f} |")
        lines.append("")
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    main()
