"""A cost as the reward: the LQR plant (envs/lqr.py) learned by every EM-family method at its
documented defaults, beside the black-box methods, and the weighting's scale-freedom.

    python scripts/reproduce_lqr.py [--seeds 5] [--out docs]

From zero gains, 20 rollouts of 50 steps an iteration, 50 iterations, ``--seeds`` seeds:
PoWER and MCEM with ``algo.kl_bound`` 1 and 2 (the documented defaults), REPS and MORE at their
defaults, CEM (the best 4, ``alpha`` 0.7) and evosax's CMA-ES and SNES at the same std (0.5).
Nothing is tuned. The return is the deterministic policy's over 10 rollouts; the optimum is
the stationary LQR gain's (``mcem_jax.envs.lqr_gain``) over the same evaluation, and the
fraction is of the gap from the start to it that a method closes.

Then the scale-freedom table: PoWER, MCEM and REPS with the rewards multiplied by 1e-3 and 1e3
and shifted by +100 (``mcem_jax.core.environment.scale_rewards``), the final return rescaled
back, on this plant and (shift +1, see docs/design.md) on the synthetic problem.

Writes ``OUT/lqr_results.md`` and ``.json`` and ``OUT/img/lqr.png``.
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

from mcem_jax.core.environment import scale_rewards
from mcem_jax.core.rollout import evaluate
from mcem_jax.envs import lqr_gain
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.plots import learning_curves
from mcem_jax.experiments.registry import get_policy
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train
from mcem_jax.training.run import make_run

ROOT = Path(__file__).resolve().parents[1]
METHODS = {  # label -> [algo] keys beside configs/lqr.toml's rollouts and sigma
    "PoWER, kl_bound 1": {"name": "power", "kl_bound": 1.0},
    "MCEM, kl_bound 2": {"name": "mcem", "kl_bound": 2.0},
    "REPS": {"name": "reps"},
    "MORE": {"name": "more"},
    "CEM": {"name": "cem", "elite": 4, "cem_alpha": 0.7},
    "CMA-ES (evosax)": {"name": "evosax:CMA_ES"},
    "SNES (evosax)": {"name": "evosax:SNES"},
}
EM_FAMILY = ("PoWER, kl_bound 1", "MCEM, kl_bound 2", "REPS", "MORE")
KL = {"power": 1.0, "mcem": 2.0}
SCALES = ((1e-3, 0.0), (1e3, 0.0), (1.0, None))     # None: the problem's shift (100 or 1)


def lqr_optimum(run, rollouts: int = 1000) -> float:
    """The LQR gain's deterministic return over ``rollouts`` evaluation rollouts."""
    T = run.eval_steps
    value, _ = evaluate(run.env, run.policy, jnp.asarray(lqr_gain(run.env.make_params())),
                        jax.random.key(0), run.env.make_params(), n=rollouts, T=T)
    return float(value)


def base_run(algo: dict, seeds: int):
    """``configs/lqr.toml``'s problem and budget with these ``[algo]`` keys."""
    return load_runs({"env": {"name": "lqr"}, "policy": {"name": "linear"},
                      "algo": {"rollouts": 20, "sigma": 0.5, **algo},
                      "train": {"iterations": 50, "seeds": seeds}})[0]


def scaled_final(run, factor: float, shift: float) -> float:
    """``run`` with its rewards ``factor r + shift``: the final return rescaled back."""
    env = run.env if (factor, shift) == (1.0, 0.0) else scale_rewards(run.env, factor, shift)
    hp = run.hparams._replace(env=env.make_params())
    policy = get_policy(env, "linear" if run.env.name == "lqr" else "default")
    r = make_run(env, policy, run.config, hp, iterations=run.iterations, seeds=run.seeds,
                 eval_steps=run.eval_steps, method=run.method)
    last = np.asarray(train(r, progress=False)["eval_return"])[:, -1]
    return float(np.mean((last - shift * run.eval_steps) / factor))


def scale_table(seeds: int) -> list[dict]:
    rows = []
    for problem, shift in (("lqr", 100.0), ("synthetic", 1.0)):
        for label, method in (("PoWER", "power"), ("MCEM", "mcem"), ("REPS", "reps")):
            algo = {"name": method} if method == "reps" else {"name": method,
                                                              "kl_bound": KL[method]}
            # the synthetic problem's seeds part chaotically from float rounding: 16 of them
            run = (base_run(algo, seeds) if problem == "lqr" else
                   load_runs(ROOT / "configs" / "synthetic.toml",
                             [f"train.seeds={max(seeds, 16)}", "train.iterations=40",
                              f'algo.name="{method}"']
                             + ([] if method == "reps" else [f"algo.kl_bound={KL[method]}"]))[0])
            base = scaled_final(run, 1.0, 0.0)
            row = dict(problem=problem, method=label, base=base, cells={})
            for factor, c in SCALES:
                c = shift if c is None else c
                got = scaled_final(run, factor, c)
                row["cells"]["+ c" if c else f"x{factor:g}"] = dict(shift=c,
                    final=got, change=(got - base) / abs(base))
            rows.append(row)
            print(problem, label, f"{base:.3f}",
                  {k: f"{v['change']:+.2%}" for k, v in row["cells"].items()}, flush=True)
    return rows


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, curves = {}, []
    optimum = start = None
    for label, algo in METHODS.items():
        run = base_run(algo, args.seeds)
        if optimum is None:
            optimum = lqr_optimum(run)
        res = train(run, progress=False)
        y = np.asarray(res["eval_return"])
        start = float(y[:, 0].mean())
        f = y[:, -1]
        rows[label] = dict(final_mean=float(f.mean()), final_sd=float(f.std()),
                           fraction=float((f.mean() - start) / (optimum - start)),
                           rollouts=int(np.asarray(res["rollouts"])[0, -1]))
        curves.append((label, res))
        print(f"{label}: {f.mean():.2f} +- {f.std():.2f}", flush=True)
    scales = scale_table(args.seeds)
    best_em = max(EM_FAMILY, key=lambda k: rows[k]["final_mean"])
    best_bb = max((k for k in rows if k not in EM_FAMILY), key=lambda k: rows[k]["final_mean"])
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=f"python scripts/reproduce_lqr.py --seeds {args.seeds}",
                  seeds=args.seeds, optimum=optimum, start=start, methods=rows,
                  best_em=best_em, best_black_box=best_bb, scales=scales,
                  wall_s=time.perf_counter() - t0)
    write_text(out / "lqr_results.json", json.dumps(report, indent=1))
    learning_curves(curves, out / "img" / "lqr.png",
                    title=f"LQR plant, reward = -cost ({args.seeds} seeds)")
    gap = rows[best_em]["final_mean"] - rows[best_bb]["final_mean"]
    within = gap >= -rows[best_bb]["final_sd"]
    md = ["# A cost as the reward: the LQR plant",
          "",
          f"Produced by `{report['command']}` at commit {report['commit']} on "
          f"{report['machine']}, {report['date']}, in {report['wall_s'] / 60:.1f} minutes.",
          "",
          "The plant and its cost are `envs/lqr.py` ([a cost as the reward](own_problem.md#a-cost-as-the-reward)); "
          "every method starts from zero gains with 20 rollouts of 50 steps an iteration for 50 "
          "iterations, at its defaults (std 0.5; `kl_bound` 1, MCEM's 2): nothing tuned. "
          f"The LQR gain's return is {optimum:.2f}, the start's {start:.2f}; the fraction is of "
          "that gap closed.",
          "",
          "| method | final return (mean +- sd) | fraction of the gap to LQR | rollouts |",
          "|---|---|---|---|"]
    for label, r in rows.items():
        md.append(f"| {label} | {r['final_mean']:.2f} +- {r['final_sd']:.2f} | "
                  f"{r['fraction']:.3f} | {r['rollouts']} |")
    md += ["", f"Best EM-family method: {best_em} ({rows[best_em]['final_mean']:.2f}); best "
           f"black-box method: {best_bb} ({rows[best_bb]['final_mean']:.2f}). The EM-family "
           f"method is {'above it or within one sd' if within else 'below it by more than one sd'}"
           f" ({gap:+.2f}).", "",
           "![learning curves](img/lqr.png)", "",
           "## Scale-freedom",
           "",
           "The same trainings with every reward `r` replaced by `a r + c`, the final return "
           "rescaled back (`(R - c H) / a`), and its change against the unscaled run (the LQR "
           "plant as above; the synthetic problem at `configs/synthetic.toml`'s settings, 40 "
           "iterations, 16 seeds, the documented bounds). The shift `c` is +100 on the LQR and "
           "+1 on the synthetic problem, whose rewards start near 1e-6: float32 rounds away "
           "what lies below `c / 2^24` ([design](design.md#kl-bounded-weighting-2026-12-22)). "
           "MCEM's iterates equal the unscaled ones to float rounding for its first updates "
           "(`tests/test_weighting.py`); on the synthetic problem its per-step exploration and "
           "random horizons then amplify that rounding, and its seeds part.",
           "", "| problem | method | final return | " + " | ".join(scales[0]["cells"])
           + " |", "|---|---|---|" + "---|" * len(scales[0]["cells"])]
    for r in scales:
        md.append(f"| {r['problem']} | {r['method']} | {r['base']:.3f} | " + " | ".join(
            f"{c['change']:+.2%}" for c in r["cells"].values()) + " |")
    worst = max(abs(c["change"]) for r in scales for c in r["cells"].values())
    md += ["", f"The largest change is {worst:.2%}."]
    write_text(out / "lqr_results.md", "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
