"""PoWER, MCEM, CMA-ES and ARS on gymnasium's MuJoCo locomotion tasks, at one budget.

    python scripts/compare_locomotion.py [--tasks Swimmer-v5,Hopper-v5,HalfCheetah-v5]
        [--seeds 5] [--iterations N] [--backend local|ray] [--out docs] [--page-only]

Each task runs every variant of ``configs/locomotion.toml`` (linear policies from zero, and
one MLP row; every method with ARS V2's observation normalisation) at one budget (``TASKS``):
the same iterations of 16 rollouts of up to 1000 steps, or, where the task names ``steps``,
until each seed has used that many environment steps; on ``flights.workers = 2`` worker
processes, or two Ray actors (``--backend ray``, ``flights.backend``). Per task it sets the
environment's name, ARS's reward shift for Hopper (``env.reward_shift = -1``: the survival
bonus taken out while learning, as the ARS code does) and the scale of EM's
exponentiated reward (per task, ``TASKS``); every return reported is the raw one. It writes, per task and
variant as each finishes (a killed script keeps the finished ones and skips them when run
again), ``OUT/locomotion_results.json``, then ``OUT/locomotion_results.md`` (final return,
environment steps used, episodes to the ARS paper's threshold where reached, wall time,
steps per second; how the curves end) and ``OUT/img/locomotion_TASK.png``.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import numpy as np
from provenance import git_commit, machine

from mcem_jax.experiments.config import apply_overrides, load_runs
from mcem_jax.experiments.plots import learning_curves
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "locomotion.toml"
# The reward thresholds of Mania, Guy & Recht (2018), Table 1 (their -v1 tasks); the -v5 tasks
# differ in details (contact model, observation ranges), so a threshold is a landmark here.
# ``em``: the reward EM learns from (envs/gymnasium_adapter.py): on Swimmer the episode's return,
# exp((R - max R) / 10) (the one scale tried: its rollouts' returns differ by tens); elsewhere
# each step's, exp(r / 1).
TASKS = {
    "Swimmer-v5": dict(threshold=325.0, em=dict(return_exp=10.0, reward_exp=0.0),
                       reward_shift=0.0, iterations=25,
                       note="EM's transform here, `env.return_exp = 10`, is the one scale "
                            "tried (Swimmer's rollouts' returns differ by tens), chosen after the "
                            "per-step transform of the earlier rows had left both EM methods "
                            "flat; every other setting is the earlier rows'."),
    # ``steps``: a budget of environment steps per seed; each variant trains until every seed
    # has used them (``train.env_steps``: Hopper's early-ending episodes, MCEM's geometric
    # horizons), at most ``cap`` iterations
    "Hopper-v5": dict(threshold=3120.0, em=dict(reward_exp=1.0, return_exp=0.0),
                      reward_shift=-1.0, steps=1_000_000, cap=4000),
    "HalfCheetah-v5": dict(threshold=3430.0, em=dict(reward_exp=1.0, return_exp=0.0),
                           reward_shift=0.0, steps=1_000_000, cap=4000),
}
EM = ("power", "mcem")
ROLLOUTS, EPISODE = 16, 1000   # every variant's rollouts an iteration, and an episode's steps


def budget_steps(iterations: int) -> int:
    """A budget of iterations as environment steps: its iterations of full episodes."""
    return iterations * ROLLOUTS * EPISODE


def record_steps(got: dict) -> int:
    """A task record's budget of environment steps (a record of an older script has only its
    iterations)."""
    return got.get("budget_steps") or budget_steps(got["iterations"])


def task_budget(task: str, iterations: int | None) -> tuple[int | None, int]:
    """``(iterations, steps)``: the budget a task trains to. ``--iterations`` (or a task
    without ``steps``) trains for iterations, ``(N, N full episodes' steps)``; a task with
    ``steps`` trains to them, ``(None, steps)``."""
    t = TASKS[task]
    if iterations or "steps" not in t:
        n = iterations or t["iterations"]
        return n, budget_steps(n)
    return None, t["steps"]
# MCEM's rollouts stop at geometric horizons (delta = 0.999 over T_max = 1000: about a third of
# the steps of a full episode), so it runs this many times the iterations for the same steps
MCEM_ITERATIONS = 3


def task_runs(task: str, seeds: int, iterations: int | None, backend: str = "local"):
    """The config's variants on ``task`` for ``iterations`` (``None``: to the task's
    ``steps``, see :func:`task_budget`), flown on ``backend``, and the settings changed (as
    ``--set`` would write them; a variant's own are set in its table)."""
    t = TASKS[task]
    raw = tomllib.loads(CONFIG.read_text(encoding="utf-8"))
    cap = None if iterations else t.get("cap")
    sets = [f'env.name="gymnasium:{task}"', f"env.reward_shift={t['reward_shift']}",
            f"train.seeds={seeds}"] + (
        [f"train.iterations={iterations}"] if cap is None else
        [f"train.iterations={cap}", f"train.env_steps={t['steps']}"]) + (
        [] if backend == "local" else [f'flights.backend="{backend}"'])
    for v in EM:
        raw["variants"][v].setdefault("env", {}).update(t["em"])
    shown = sets + [f"variants.{v}.env.{k}={x}" for v in EM for k, x in t["em"].items() if x]
    if cap is None:                  # trained to the budget, MCEM needs no more iterations
        for v, table in raw["variants"].items():
            if table["algo"]["name"] == "mcem":
                table.setdefault("train", {})["iterations"] = MCEM_ITERATIONS * iterations
                shown.append(f"variants.{v}.train.iterations={MCEM_ITERATIONS * iterations}")
    return load_runs(apply_overrides(raw, sets)), shown


def summarise(task: str, run, res: dict) -> dict:
    """One variant's row: final return over seeds, steps used, episodes to the threshold, wall
    time and steps per second, and the slope of the last third of its mean curve."""
    y, steps, rollouts = (np.asarray(res[k], float) for k in ("eval_return", "env_steps",
                                                               "rollouts"))
    thr = TASKS[task]["threshold"]
    reached = [int(rollouts[s, int(np.argmax(y[s] >= thr))]) for s in range(y.shape[0])
               if np.any(y[s] >= thr)]
    n = y.shape[1]
    tail = slice(max(0, n - 1 - n // 3), n)
    x, m = steps.mean(0)[tail], y.mean(0)[tail]
    slope = float(np.polyfit(x, m, 1)[0] * 1e5) if len(x) > 1 and np.ptp(x) > 0 else 0.0
    return dict(variant=run.name, label=run.label, method=run.method.name,
                policy=run.policy.name, params=int(run.policy.n_params),
                final_mean=float(y[:, -1].mean()), final_sd=float(y[:, -1].std()),
                start_mean=float(y[:, 0].mean()), env_steps=float(steps[:, -1].mean()),
                episodes=int(rollouts[0, -1]), reached=len(reached), seeds=int(y.shape[0]),
                episodes_to_threshold=float(np.median(reached)) if reached else None,
                wall_s=float(res["wall_s"]),
                steps_per_s=float(steps[:, -1].sum() / res["wall_s"]),
                slope_per_1e5_steps=slope,
                curve_mean=y.mean(0).tolist(), curve_sd=y.std(0).tolist(),
                curve_steps=steps.mean(0).tolist())


def trained_to_budget(got: dict) -> bool:
    """Whether a task's variants trained to its step budget (``train.env_steps``), not for its
    iterations."""
    return any(x.startswith("train.env_steps=") for x in got["sets"])


def at_budget(res: dict, budget: float) -> tuple[float, float, int]:
    """``(mean, sd, short)`` over seeds of the return at the last iteration whose environment
    steps are within ``budget``; ``short``: the seeds whose run ended with fewer steps (read at
    their end, under the budget)."""
    y, steps = np.asarray(res["eval_return"], float), np.asarray(res["env_steps"], float)
    idx = [int(np.flatnonzero(steps[s] <= budget)[-1]) for s in range(y.shape[0])]
    got = np.array([y[s, i] for s, i in enumerate(idx)])
    return float(got.mean()), float(got.std()), int(np.sum(steps[:, -1] < budget))


def _at(r: dict) -> tuple[float, float]:
    """A row's return at the step budget (mean, sd over seeds), or its final one."""
    return r.get("budget_mean", r["final_mean"]), r.get("budget_sd", r["final_sd"])


def verdict(rows: list[dict]) -> str | None:
    """Swimmer's target: the best of PoWER and MCEM reaches ARS's final return (its mean at
    least ARS's mean less one sd over seeds)."""
    by = {r["variant"]: r for r in rows}
    if "ars" not in by or not any(v in by for v in EM):
        return None
    best = max((by[v] for v in EM if v in by), key=lambda r: _at(r)[0])
    (bm, bs), (am, asd) = _at(best), _at(by["ars"])
    met = bm >= am - asd
    return (f"**Target {'met' if met else 'not met'}**: at the step budget, the best of PoWER "
            f"and MCEM ({best['label']}) is at {bm:.1f} +- {bs:.1f}, ARS V2-t at {am:.1f} +- "
            f"{asd:.1f} (reaching it: at least ARS's mean less one sd).")


# the reward's scale found from the batch (issue 45): each tuned row and its default-kl_bound
# row, and the families the "beyond the peers" check compares
KL_ROWS = {"power": "power_kl", "mcem": "mcem_kl"}
EM_DEFAULTS = ("power_kl", "mcem_kl", "reps", "more")
BLACK_BOX = ("ars", "cmaes", "ars_mlp")


def scale_free_lines(rows: list[dict], kl_rows: dict = KL_ROWS, black_box=BLACK_BOX,
                     where: str = "at the step budget") -> list[str]:
    """Issue 45's two checks, ``where`` the rows are read, where the rows are there: each
    default-``kl_bound`` row against its tuned row (``kl_rows``: tuned -> default; at least its
    mean less its sd: no hand tuning), and the best of PoWER's and MCEM's default-``kl_bound``
    rows, REPS and MORE against the best ``black_box`` row (above it, or within its sd)."""
    by = {r["variant"]: r for r in rows}
    out = []
    pairs = [(by[t], by[k]) for t, k in kl_rows.items() if t in by and k in by]
    if pairs:
        parts = []
        for tuned, kl in pairs:
            (km, _), (tm, ts) = _at(kl), _at(tuned)
            parts.append(f"{kl['label']} {km:.1f} against {tuned['label']} {tm:.1f} +- "
                         f"{ts:.1f}: {'reached' if km >= tm - ts else f'short by {tm - ts - km:.1f}'}")
        out.append("No hand tuning (a default-`kl_bound` row, learning from the raw reward, "
                   f"at least its tuned row's mean less one sd, {where}): "
                   + "; ".join(parts) + ".")
    em = [by[v] for v in EM_DEFAULTS if v in by]
    bb = [by[v] for v in black_box if v in by]
    if em and bb:
        e, b = max(em, key=lambda r: _at(r)[0]), max(bb, key=lambda r: _at(r)[0])
        (em_, _), (bm, bs) = _at(e), _at(b)
        word = ("above it" if em_ >= bm else "within one sd of it" if em_ >= bm - bs else
                f"below it by {bm - bs - em_:.1f} more than its sd")
        out.append(f"Beyond the peers (the best EM-family row at documented defaults against "
                   f"the best black-box row, {where}): {e['label']} {em_:.1f} "
                   f"against {b['label']} {bm:.1f} +- {bs:.1f}: {word}"
                   + ("" if len(em) == len(EM_DEFAULTS) else
                      f" ({len(em)} of the {len(EM_DEFAULTS)} rows run; not run: "
                      + ", ".join(v for v in EM_DEFAULTS if v not in by) + ")") + ".")
    return out


def earlier_line(earlier: list[dict], sets: list[str]) -> str:
    """The rows a ``--rerun`` or a new budget replaced: each with its commit, its overrides
    that are not among today's ``sets`` (the task's and its own), and its environment steps
    per second."""
    def own(r):
        return " ".join(x for x in r["sets"] if x not in sets and (
            not x.startswith("variants.") or f"variants.{r['variant']}." in x))
    return "Measured before: " + "; ".join(
        f"{r['label']} at commit {r['commit']} ("
        + (f"`{own(r)}`" if own(r) else "today's settings, a row measured again")
        + f"): {r['final_mean']:.1f} +- {r['final_sd']:.1f}, {r['steps_per_s']:.0f} env "
          "steps / s" for r in earlier) + "."


def speed_line(rows: list[dict], earlier: list[dict], sets: list[str]) -> str | None:
    """Each row's wall time per environment step against the last earlier row of its variant
    trained with other settings than today's ``sets`` (the budget it replaced; a row measured
    again at today's settings is not what a row is compared with): that row's steps/s over
    this one's, under 1 faster now. ``None`` if no row has one."""
    last = {r["variant"]: r for r in earlier if r.get("sets") != sets}
    pairs = [(r, last[r["variant"]]) for r in rows if r["variant"] in last]
    if not pairs:
        return None
    ratio = {r["variant"]: b["steps_per_s"] / r["steps_per_s"] for r, b in pairs}
    slower = [r["label"] for r, _ in pairs if ratio[r["variant"]] > 1]
    return ("Wall time per environment step against each variant's row measured before "
            "(its steps/s over this row's; under 1x is faster now): " + "; ".join(
                f"{r['label']} {ratio[r['variant']]:.2f}x ({r['steps_per_s']:.0f} against "
                f"{b['steps_per_s']:.0f} steps/s)" for r, b in pairs) + ". "
            + (f"Slower per step now: {', '.join(slower)}." if slower else
               "Every one is at most the time per step measured before."))


def trend(r: dict) -> str:
    s = r["slope_per_1e5_steps"]
    spread = max(r["final_sd"], 1.0)
    word = ("still rising" if s * 2 > spread else "falling" if -s * 2 > spread else
            "about flat")
    return f"{r['label']}: {word} ({s:+.1f} per 10^5 steps over the last third)"


def page(report: dict) -> str:
    md = ["# MuJoCo locomotion: PoWER, MCEM, CMA-ES and ARS", "",
          f"Produced by `{report['command']}` at commit {report['commit']} on "
          f"{report['machine']}, {report['date']}, from `configs/locomotion.toml`.", "",
          "Every method flies 16 rollouts of up to 1000 steps an iteration, the same "
          "iterations per task (the budget below; MCEM, whose geometric horizons stop its "
          f"rollouts at about a third of an episode, {MCEM_ITERATIONS}x as many, for about the "
          "same environment steps) or, where a task's budget says so, as many as use its "
          "environment steps, through gymnasium on 2 workers (`flights.workers = 2`: worker "
          "processes, or Ray actors where a task's overrides name `flights.backend`), each "
          "with ARS V2's observation normalisation "
          "(`algo.normalize_obs`). The return is the deterministic policy's over 2 "
          "evaluation episodes, raw (PoWER and MCEM learn from an exponentiated reward, "
          "named per task in its overrides: `env.return_exp`, the episode's return "
          "`exp((R - max R) / s)` over the batch, or `env.reward_exp`, each step's "
          "`exp(r / s)`; the `kl_bound` rows, REPS and MORE learn from the raw reward, "
          "their temperature found from each batch). "
          "Episodes to the threshold: the median over the seeds that reached the ARS paper's "
          "threshold (Mania, Guy & Recht 2018, Table 1, on the -v1 tasks), of the rollouts "
          "used to reach it. Wall times are of a shared 2-core machine and move with its "
          "load" + (f" ({report['note']})" if report.get("note") else "") + ".", ""]
    for task, got in report["tasks"].items():
        rows = got["rows"]
        t = TASKS.get(task, {})
        to_budget = trained_to_budget(got)
        steps = record_steps(got)
        budget = (f"Budget: {steps} environment steps" + (
                  f", {got['iterations']} iterations of {ROLLOUTS} full episodes"
                  if got.get("iterations") else "") + "; every variant trains each "
                  f"seed until it has used them, then holds it (`train.env_steps`), at most "
                  f"{got.get('cap', t.get('cap'))} iterations"
                  if to_budget else
                  f"Budget: {got['iterations']} iterations x {ROLLOUTS} rollouts = "
                  f"{got['iterations'] * ROLLOUTS} episodes (at most {steps} "
                  "environment steps)")
        md += [f"## {task}", "",
               f"{budget}; threshold {t.get('threshold', float('nan')):g}; "
               f"{got['seeds']} seeds. Overrides: `{' '.join(got['sets'])}`.", "",
               f"The return at the budget of {steps} environment steps is "
               "each seed's at its last iteration within it (a method whose episodes end "
               "early, or whose geometric horizons are shorter, uses fewer steps an iteration: "
               "its seeds that ended under the budget are counted, read at their end).", "",
               "| variant | parameters | final return (mean +- sd) | env steps used | "
               "return at the step budget | episodes to threshold (seeds) | wall s | "
               "env steps / s |",
               "|---|---:|---|---:|---|---|---:|---:|"]
        for r in rows:
            hit = (f"{r['episodes_to_threshold']:.0f} ({r['reached']} of {r['seeds']})"
                   if r["episodes_to_threshold"] is not None else f"not reached (0 of "
                   f"{r['seeds']})")
            later = (f" (commit {r['commit']})" if r.get("commit") not in (None, report["commit"])
                     else "")
            budget = "-" if "budget_mean" not in r else (
                f"{r['budget_mean']:.1f} +- {r['budget_sd']:.1f}"
                + (f" ({r['budget_short']} of {r['seeds']} under it)" if r["budget_short"] else ""))
            md.append(f"| {r['label']}{later} | {r['params']} | {r['final_mean']:.1f} +- "
                      f"{r['final_sd']:.1f} | {r['env_steps']:.0f} | {budget} | {hit} | "
                      f"{r['wall_s']:.0f} | {r['steps_per_s']:.0f} |")
        v = verdict(rows) if task == "Swimmer-v5" else None
        earlier = got.get("earlier", [])
        speed = speed_line(rows, earlier, got["sets"])
        md += [""] + ([v, ""] if v else []) + ([t["note"], ""] if t.get("note") else []) + (
            [earlier_line(earlier, got["sets"]), ""] if earlier else []) + (
            [speed, ""] if speed else []) + [
            x for line in scale_free_lines(rows) for x in (line, "")] + [
            "How the curves end: " + "; ".join(trend(r) for r in rows) + ".", "",
            f"![{task}](img/locomotion_{task}.png)", ""]
    return "\n".join(md)


def join_notes(old: str | None, new: str) -> str:
    """The report's note with ``new`` added (a note of the same text is not repeated): each
    run's conditions stay beside the rows measured under them."""
    return new if not old else old if new in old.split("; ") else f"{old}; {new}"


def task_record(got: dict | None, commit: str | None, task: str, seeds: int,
                iterations: int | None, steps: int, sets: list[str]) -> dict:
    """A task's record to train into: ``got`` (the report's, made by ``commit``) when its
    seeds and budget are today's; at a new budget, its rows move to its earlier rows (each
    with its commit and settings) and its results go; at other seeds, a new record."""
    if got and record_steps(got) != steps:
        got = dict(got, rows=[], results={}, earlier=got.get("earlier", []) + [
            dict(r, commit=r.get("commit") or commit, sets=got["sets"]) for r in got["rows"]])
    if not got or got["seeds"] != seeds:
        got = dict(seeds=seeds, sets=sets, rows=[], results={})
    return dict(got, iterations=iterations, budget_steps=steps,
                cap=None if iterations else TASKS[task].get("cap"))


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--iterations", type=int, default=None,
                    help="per task (default: the task's own, see TASKS)")
    ap.add_argument("--variants", default=None, help="comma-separated (default: all)")
    ap.add_argument("--rerun", default=None,
                    help="comma-separated variants to measure again: their rows move to the "
                         "task's earlier rows, shown with the commit and settings they had")
    ap.add_argument("--backend", default="local", choices=("local", "ray"),
                    help="the flights backend (flights.backend; ray: pip install -e '.[ray]')")
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite the page from OUT/locomotion_results.json")
    ap.add_argument("--note", help="a line about the run's conditions, added to the report's "
                                   "and shown on the page (e.g. what else ran beside it)")
    args = ap.parse_args()
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    path = out / "locomotion_results.json"
    report = json.loads(path.read_text()) if path.is_file() else {"tasks": {}}
    tasks = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise SystemExit(f"--tasks: unknown {unknown}; known: {list(TASKS)}")
    command = ("python scripts/compare_locomotion.py" + (f" --seeds {args.seeds}")
               + (f" --iterations {args.iterations}" if args.iterations else ""))
    started = git_commit()           # the code this process runs (a row ends hours later)
    partial = bool(args.variants or args.rerun) or set(tasks) != set(TASKS)
    if args.page_only or (partial and "commit" in report):
        # the page of the measured run: its provenance, not today's (rows measured later by a
        # partial run carry their own commit)
        report.setdefault("command", command)
    else:
        report.update(commit=started, machine=machine(), date=time.strftime("%Y-%m-%d"),
                      command=command)
    if args.note:                    # added to the conditions of the runs recorded before
        report["note"] = join_notes(report.get("note"), args.note)
    if not args.page_only:
        for task in tasks:
            iterations, steps = task_budget(task, args.iterations)
            runs, sets = task_runs(task, args.seeds, iterations, args.backend)
            keep = None if args.variants is None else set(args.variants.split(","))
            got = task_record(report["tasks"].get(task), report.get("commit"), task,
                              args.seeds, iterations, steps, sets)
            for v in (args.rerun or "").split(","):
                old = [r for r in got["rows"] if r["variant"] == v]
                if old:
                    got.setdefault("earlier", []).extend(
                        dict(r, commit=r.get("commit") or report.get("commit"), sets=got["sets"]) for r in old)
                    got["rows"] = [r for r in got["rows"] if r["variant"] != v]
                    got["results"].pop(v, None)
            got["sets"] = sets
            for run in runs:
                if (keep is not None and run.name not in keep) or any(
                        r["variant"] == run.name for r in got["rows"]):
                    continue
                res = train(run, progress=False)
                got["rows"].append(dict(summarise(task, run, res), commit=started))
                got["results"][run.name] = {k: np.asarray(res[k]).tolist() for k in
                                            ("eval_return", "env_steps", "rollouts",
                                             "iteration")} | {"wall_s": res["wall_s"]}
                report["tasks"][task] = got
                write_text(path, json.dumps(report, indent=1))
                print(f"{task} {run.label}: {got['rows'][-1]['final_mean']:.1f} +- "
                      f"{got['rows'][-1]['final_sd']:.1f} in {res['wall_s']:.0f} s", flush=True)
    for got in report["tasks"].values():       # every row read at the step budget too
        got["budget_steps"] = record_steps(got)
        got["to_budget"] = trained_to_budget(got)
        for r in got["rows"]:
            if r["variant"] in got["results"]:
                r["budget_mean"], r["budget_sd"], r["budget_short"] = at_budget(
                    got["results"][r["variant"]], got["budget_steps"])
    write_text(path, json.dumps(report, indent=1))
    for task, got in report["tasks"].items():
        labels = {r["variant"]: r["label"] for r in got["rows"]}
        curves = [(labels[v], {k: np.asarray(x) for k, x in res.items()})
                  for v, res in got["results"].items()]
        learning_curves(curves, out / "img" / f"locomotion_{task}.png",
                        title=f"{task}: {got['seeds']} seeds")
    write_text(out / "locomotion_results.md", page(report))
    print(f"wrote {out}/locomotion_results.md, .json, img/locomotion_*.png")


if __name__ == "__main__":
    main()
