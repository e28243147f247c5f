"""MCEM and PoWER on gymnasium environments, flown outside JAX through ask/tell.

    python scripts/reproduce_gymnasium.py [--seeds 5] [--iterations 20] [--out docs]

CartPole-v1 (the 500-step cap is the best return), MuJoCo's InvertedPendulum-v5 (1 a step
alive, 1000 steps at most) and Pendulum-v1 (a cost: learned from ``exp(r / 2)`` with
``env.reward_exp = 2``, reported as the raw return), each with a linear policy from zero
gains, 10 rollouts per iteration. PoWER and MCEM draw their exploration once per rollout;
MCEM runs with long reward horizons (``gamma`` 0.99, ``delta`` 0.999) and with the thesis's
(0.95, 0.99); CEM (3 elites of 10 candidates) beside them; and PoWER and MCEM at their
documented ``kl_bound``, REPS and MORE, each learning from the raw reward (Pendulum's
transform off), with the two checks of issue 45 under each table. Beside them, the wall time of one iteration of the same size on a JAX environment (the
synthetic problem's MCEM update, 10 rollouts of 500 steps, one seed), measured in this run.
Writes ``OUT/gymnasium_results.{md,json}`` and ``OUT/img/gymnasium.png``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from compare_locomotion import scale_free_lines
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.plots import learning_curves
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import atomic
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
BASE = """
[env]
name = "gymnasium:{env}"
{extra}
[policy]
name = "linear"
[algo]
rollouts = 10
sigma = 0.5
[train]
eval_rollouts = 5
eval_steps = {T}
[variants.power]
label = "PoWER"
algo.name = "power"
algo.H = {T}
algo.exploration = "episode"
[variants.mcem_long]
label = "MCEM, gamma 0.99, delta 0.999"
algo.name = "mcem"
algo.T_max = {T}
algo.exploration = "episode"
algo.gamma = 0.99
algo.delta = 0.999
[variants.mcem_thesis]
label = "MCEM, gamma 0.95, delta 0.99 (thesis)"
algo.name = "mcem"
algo.T_max = {T}
algo.exploration = "episode"
algo.gamma = 0.95
algo.delta = 0.99
[variants.cem]
label = "CEM, 3 elites"
algo.name = "cem"
algo.H = {T}
algo.elite = 3
# the reward's scale found from the batch (issue 45): every transform off, documented defaults
[variants.power_kl]
label = "PoWER, kl_bound 1"
env.reward_exp = 0.0
algo.name = "power"
algo.H = {T}
algo.exploration = "episode"
algo.kl_bound = 1.0
[variants.mcem_kl]
label = "MCEM, kl_bound 2"
env.reward_exp = 0.0
algo.name = "mcem"
algo.T_max = {T}
algo.exploration = "episode"
algo.gamma = 0.99
algo.delta = 0.999
algo.kl_bound = 2.0
[variants.reps]
label = "REPS"
env.reward_exp = 0.0
algo.name = "reps"
algo.H = {T}
[variants.more]
label = "MORE"
env.reward_exp = 0.0
algo.name = "more"
algo.H = {T}
"""
# issue 45's checks (compare_locomotion.scale_free_lines): each tuned row and its
# default-kl_bound row, and the black-box rows the EM family is compared with
KL_ROWS = {"power": "power_kl", "mcem_long": "mcem_kl"}
BLACK_BOX = ("cem",)
ENVS = {"CartPole-v1": dict(T=500, extra="", best=500.0),
        "InvertedPendulum-v5": dict(T=1000, extra="", best=1000.0),
        "Pendulum-v1": dict(T=200, extra="reward_exp = 2.0", best=None)}


def jax_iteration_s(T: int) -> float:
    """One training iteration (evaluation + MCEM update) of the same size on the synthetic
    problem (JAX), compiled: the median of 7 calls, each ended by block_until_ready."""
    import jax
    import jax.numpy as jnp

    from mcem_jax.training.loop import make_step, seed_keys

    run = load_runs(ROOT / "configs" / "synthetic.toml",
                    ["algo.rollouts=10", f"algo.T_max={T}", "train.seeds=1",
                     "train.eval_rollouts=5", f"train.eval_steps={T}"])[0]
    alg, step = make_step(run)
    state = alg.init(jnp.asarray(run.theta0, jnp.float32))
    args = (state, seed_keys(run)[0], jnp.int32(0), jax.tree.map(jnp.asarray, run.hparams))
    f = jax.jit(step).lower(*args).compile()
    jax.block_until_ready(f(*args))
    times = []
    for _ in range(7):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite OUT/gymnasium_results.md from OUT/gymnasium_results.json")
    ap.add_argument("--note", help="a line about the run's conditions (what else ran beside "
                                   "it), kept in the report and shown on the page")
    args = ap.parse_args()
    if args.page_only:
        report = json.loads((args.out / "gymnasium_results.json").read_text())
        if args.note:
            report["note"] = args.note
            with atomic(args.out / "gymnasium_results.json") as f:
                json.dump(report, f, indent=1)
        write_page(report, args.out, int(report["command"].split("--seeds ")[1].split()[0]))
        return
    (args.out / "img").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=f"python scripts/reproduce_gymnasium.py --seeds {args.seeds} "
                          f"--iterations {args.iterations}", envs={},
                  **({"note": args.note} if args.note else {}))
    panels = []
    for env_id, spec in ENVS.items():
        with tempfile.TemporaryDirectory() as tmp:         # the config, never left in OUT
            path = Path(tmp) / f"gymnasium_{env_id}.toml"
            path.write_text(BASE.format(env=env_id, T=spec["T"], extra=spec["extra"]))
            runs = load_runs(path, [f"train.seeds={args.seeds}",
                                    f"train.iterations={args.iterations}"])
        rows = {}
        for run in runs:
            res = train(run, progress=False)
            y = res["eval_return"]
            per_it = (res["wall_s"] - res["first_iteration_s"]) / max(run.iterations - 1, 1)
            rows[run.label] = dict(variant=run.name, label=run.label,
                                   start=float(y[:, 0].mean()), final_mean=float(y[:, -1].mean()),
                                   final_sd=float(y[:, -1].std()),
                                   best_seed=float(y[:, -1].max()), iteration_s=per_it / run.seeds,
                                   reached_best=(int(np.sum(y[:, -1] >= spec["best"]))
                                                 if spec["best"] else None))
            panels.append((f"{env_id}: {run.label}", res))
            print(f"{env_id} {run.label}: {y[:, 0].mean():.1f} -> {y[:, -1].mean():.1f} +- "
                  f"{y[:, -1].std():.1f}; {per_it / run.seeds * 1e3:.0f} ms per seed-iteration",
                  flush=True)
        report["envs"][env_id] = dict(rows=rows, steps=spec["T"], best=spec["best"],
                                      jax_iteration_s=jax_iteration_s(spec["T"]))
        learning_curves([(lab, res) for lab, res in panels if lab.startswith(env_id)],
                        args.out / "img" / f"gymnasium_{env_id.split('-')[0].lower()}.png",
                        title=f"{env_id}, linear policy, 10 rollouts per iteration")
    report["wall_s"] = time.perf_counter() - t0
    with atomic(args.out / "gymnasium_results.json") as f:
        json.dump(report, f, indent=1)
    write_page(report, args.out, args.seeds)


def write_page(report: dict, out: Path, seeds: int) -> None:
    """``OUT/gymnasium_results.md`` from the report (``--page-only``: from its JSON)."""
    lines = ["# gymnasium environments through ask/tell (generated)", "",
             f"`{report['command']}`; commit {report['commit']}, {report['machine']}, "
             f"{report['date']}, {report['wall_s']:.0f} s. A linear policy from zero gains, "
             "exploration once per rollout (std 0.5 per gain), 10 rollouts per iteration, "
             f"{seeds} seeds; the return is the mean raw return of 5 deterministic "
             "episodes. Pendulum's PoWER, MCEM and CEM rows learn from exp(r / 2); the "
             "`kl_bound` rows, REPS and MORE from the raw reward, every transform off. 'JAX' "
             "is one iteration of the same "
             "size (10 rollouts, 5 evaluation episodes, the same steps) of MCEM on the "
             "synthetic problem, measured in the same run. 'Improved' means a final mean "
             "above the start by more than two standard errors over the seeds."
             + (f" Conditions: {report['note']}." if report.get("note") else ""), ""]
    for env_id, block in report["envs"].items():
        img = f"img/gymnasium_{env_id.split('-')[0].lower()}.png"
        lines += [f"## {env_id}", "", f"![{env_id}]({img})", "",
                  "| method | start | final (mean +- sd) | best seed | seeds at the cap | "
                  "wall per iteration and seed |", "|---|---|---|---|---|---|"]
        for label, r in block["rows"].items():
            cap = "" if r["reached_best"] is None else f"{r['reached_best']}/{seeds}"
            lines.append(f"| {label} | {r['start']:.1f} | {r['final_mean']:.1f} +- "
                         f"{r['final_sd']:.1f} | {r['best_seed']:.1f} | {cap} | "
                         f"{r['iteration_s'] * 1e3:.0f} ms |")
        better = [lab for lab, r in block["rows"].items()
                  if r["final_mean"] - r["start"] > 2 * r["final_sd"] / np.sqrt(seeds)]
        worse = [lab for lab in block["rows"] if lab not in better]
        quote = lambda labs: "; ".join(f"'{lab}'" for lab in labs) or "none"
        lines += ["", f"Improved: {quote(better)}. Not improved: {quote(worse)}."]
        rows = [dict(r, variant=r.get("variant"), label=label)
                for label, r in block["rows"].items()]
        lines += [x for line in scale_free_lines(rows, KL_ROWS, BLACK_BOX, "final return")
                  for x in ("", line)]
        lines += ["", f"JAX environment, same size: {block['jax_iteration_s'] * 1e3:.2f} ms per "
                  "iteration and seed (compiled, median of 7 calls).", ""]
    with atomic(out / "gymnasium_results.md") as f:
        f.write("\n".join(lines))
    print(f"wrote {out / 'gymnasium_results.md'}, .json in {report['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
