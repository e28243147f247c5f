"""Where MCEM loses to PoWER, and why: ablations of its pieces, and every method tuned on an
equal budget.

    python scripts/mcem_ablations.py [--quick] [--seeds 10] [--out docs] [--only PROBLEM ...]
                                     [--sections ablations tuning]

**Ablations.** On each problem, MCEM as the project runs it, and MCEM with one piece switched
at a time: the horizon prior (geometric -> fixed, ``algo.horizon``), the reward weights
``b(t)`` (geometric -> uniform, ``algo.weights``), the score that ranks rollouts for selection
and reuse (reward per step -> total, ``"return"``, or the horizon-corrected ``"detrended"``,
``algo.score``); PoWER beside them. Every variant on the same seeds.

**Equal tuning budgets.** MCEM, PoWER, CEM and eNAC (the best gradient method of
docs/comparison.md) each get the same 9 points over two of their own hyperparameters, by one
rule: the exploration (or search) std at 1/3, 1 and 3 times the problem's, and three values of
the method's second knob (MCEM ``delta`` 0.97, 0.99, 0.999, ``gamma`` kept as far below it as in
the set-up; PoWER ``H`` at 1/4, 1/2 and all of
the horizon; CEM the elite fraction 0.05, 0.2, 0.5; eNAC the learning rate at 1/10, 1 and 10
times its default). Each point is
trained on ``TUNE_SEEDS`` seeds; the best point by final return is then trained on ``--seeds``
fresh seeds, beside the method's defaults.

Problems: the synthetic problem at noise 0.003, 0.01 and 0.03 (50 rollouts, 100 iterations),
the movement primitive in Kober's set-up (``configs/movement_primitive.toml``: one rollout per
iteration, the best 10 reused; the baselines get the same rollouts in batches of 10), RobBa
(``configs/robba.toml``) and the helicopter (``configs/helicopter.toml``: its MCEM and PoWER
variants, CEM and eNAC on the same rollouts; over an hour on 2 cores). ``--quick`` runs a
small profile (the synthetic problem at 0.01 and the movement primitive, fewer iterations and
seeds) in a few minutes. ``--sections tuning`` reruns only the tuning, keeping the ablations
on disk (and what made them).

Writes ``OUT/ablations_results.{md,json}`` and ``OUT/img/ablations_*.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from optimum import load as load_optimum
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import atomic, write_text
from mcem_jax.training.loop import train_grouped

ROOT = Path(__file__).resolve().parents[1]
TUNE_SEEDS = 3
SIGMA_FACTORS = (0.33, 1.0, 3.0)

ABLATIONS = {   # label -> overrides on the problem's MCEM
    "MCEM": [],
    "fixed horizon": ['algo.horizon="fixed"'],
    "uniform b(t)": ['algo.weights="uniform"'],
    "ranked by return": ['algo.score="return"'],
    "ranked detrended": ['algo.score="detrended"'],
}


def synthetic(noise):
    """The thesis's 2-D problem; MCEM and PoWER keep the best 5 of 50 (so the ranking acts)."""
    base = {"env": {"name": "synthetic", "noise": noise}, "policy": {"theta0": [0.0, 0.0]},
            "train": {"eval_rollouts": 10, "eval_steps": 100}}
    em = {"rollouts": 50, "sigma": 1.0, "elite": 5}
    return dict(config=base, iterations=100, quick_iterations=40, sigma=[1.0, 1.0], T=100,
                jstar=f"noise {noise}",
                methods={"MCEM": {"algo": {**em, "name": "mcem", "T_max": 100}},
                         "PoWER": {"algo": {**em, "name": "power", "H": 100}},
                         "CEM": {"algo": {"name": "cem", "rollouts": 50, "H": 100, "sigma": 1.0,
                                          "elite": 5, "cem_alpha": 0.7}},
                         "eNAC": {"algo": {"name": "enac", "rollouts": 50, "H": 100,
                                           "sigma": 1.0, "lr": 1.0}}},
                tune=True)


def primitive():
    """Kober's set-up for MCEM and PoWER (configs/movement_primitive.toml); the baselines get
    the same 1000 rollouts as 100 iterations of 10."""
    base = {"env": {"name": "movement_primitive"}, "policy": {"name": "linear"},
            "train": {"eval_rollouts": 1, "eval_steps": 100}}
    kober = {"rollouts": 1, "sigma": 1.0, "exploration": "episode", "reuse": 10, "elite": 10}
    batch = {"rollouts": 10, "H": 100, "sigma": 1.0}
    return dict(config=base, iterations=1000, quick_iterations=300, sigma=[1.0] * 10, T=100,
                jstar="movement primitive",
                methods={"MCEM": {"algo": {**kober, "name": "mcem", "T_max": 100}},
                         "PoWER": {"algo": {**kober, "name": "power", "H": 100}},
                         "CEM": {"algo": {**batch, "name": "cem", "elite": 2},
                                 "iterations": 0.1},
                         "eNAC": {"algo": {**batch, "name": "enac", "lr": 1.0,
                                           "exploration": "episode"}, "iterations": 0.1}},
                tune=True)


def robba():
    """configs/robba.toml's set-up (20 rollouts, exploration once per rollout, reuse 20)."""
    base = {"env": {"name": "robba"}, "train": {"eval_rollouts": 5, "eval_steps": 200}}
    sigma = [17.0, 1.2, 6.0, 0.45]
    em = {"rollouts": 20, "sigma": sigma, "exploration": "episode", "reuse": 20}
    return dict(config=base, iterations=15, quick_iterations=5, sigma=sigma, T=200, jstar=None,
                methods={"MCEM": {"algo": {**em, "name": "mcem", "T_max": 200, "gamma": 0.99,
                                           "delta": 0.999}},
                         "PoWER": {"algo": {**em, "name": "power", "H": 200}},
                         "CEM": {"algo": {"name": "cem", "rollouts": 20, "H": 200,
                                          "sigma": sigma, "elite": 4}},
                         "eNAC": {"algo": {"name": "enac", "rollouts": 20, "H": 200,
                                           "sigma": sigma, "lr": 1.0,
                                           "exploration": "episode"}}},
                tune=True)


def helicopter():
    """configs/helicopter.toml (the tuned set-up): its MCEM and PoWER variants, on 5 seeds as
    in its reproduction for the ablations; CEM and eNAC on the same environment, rollouts,
    horizon, exploration std and evaluation."""
    import tomllib

    path = ROOT / "configs" / "helicopter.toml"
    table = tomllib.loads(path.read_text())
    base = {k: v for k, v in table.items() if k not in ("variants", "algo", "title")}
    a = table["algo"]
    same = {"rollouts": a["rollouts"], "H": a["H"], "sigma": a["sigma"]}
    return dict(config=path, iterations=60, quick_iterations=5, sigma=a["sigma"], T=a["T_max"],
                jstar=None, seeds=5,
                methods={"MCEM": {"variant": "mcem",    # gamma, delta for the tuning grid
                                  "algo": {"gamma": a["gamma"], "delta": a["delta"]}},
                         "PoWER": {"variant": "power"},
                         "CEM": {"config": base, "algo": {**same, "name": "cem",
                                                          "elite": a["elite"]}},
                         "eNAC": {"config": base, "algo": {**same, "name": "enac", "lr": 1.0,
                                                           "exploration": a["exploration"]}}},
                tune=True)


PROBLEMS = {"synthetic 0.003": lambda: synthetic(0.003), "synthetic 0.01": lambda: synthetic(0.01),
            "synthetic 0.03": lambda: synthetic(0.03), "movement primitive": primitive,
            "RobBa": robba, "helicopter": helicopter}
QUICK = ["synthetic 0.01", "movement primitive"]
SECTIONS = ("ablations", "tuning")


def sets_of(d: dict, prefix: str = "") -> list[str]:
    """A nested dict of config values as ``--set`` overrides."""
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += sets_of(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}={json.dumps(v)}")
    return out


def runs_of(problem: dict, method: str, extra: list[str], iterations: int, seeds: int,
            seed: int = 0):
    """The run of ``method`` on ``problem`` with ``extra`` overrides."""
    spec = dict(problem["methods"][method])
    variant = spec.pop("variant", None)
    config = spec.pop("config", problem["config"])
    # a fraction: this method's iterations relative to the problem's (same rollouts in all)
    its = max(1, round(spec.pop("iterations", 1.0) * iterations))
    sets = sets_of(spec) + list(extra) + [f"train.iterations={its}", f"train.seeds={seeds}",
                                           f"train.seed={seed}"]
    if variant is not None:
        config = one_variant(config, variant)  # the overrides then reach that variant only
    runs = load_runs(config, sets)
    return runs[0]


def one_variant(path: Path, variant: str) -> dict:
    """The TOML config at ``path`` as a table without variants: its ``variant`` merged in."""
    import tomllib

    table = tomllib.loads(Path(path).read_text())
    chosen = table.pop("variants")[variant]
    chosen.pop("label", None)

    def merge(base: dict, extra: dict) -> dict:
        out = dict(base)
        for k, v in extra.items():
            out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) else v
        return out
    return merge(table, chosen)


def summary(res) -> dict:
    y = res["eval_return"]
    return dict(final_mean=float(y[:, -1].mean()), final_sd=float(y[:, -1].std()),
                start=float(y[:, 0].mean()), curve=y.mean(0).tolist(),
                rollouts=res["rollouts"].mean(0).tolist())


def tune_grid(problem: dict, method: str) -> tuple[list[str], list[list[str]], list]:
    """The 9 points of ``method``: (axis names, overrides per point, axis values)."""
    sig = problem["sigma"]
    spec = problem["methods"][method]
    sigmas = [[round(f * s, 6) for s in sig] for f in SIGMA_FACTORS]
    if method == "MCEM":
        second = ("algo.delta", [0.97, 0.99, 0.999])      # gamma moves with it (below)
    elif method == "PoWER":
        T = problem["T"]
        second = ("algo.H", [T // 4, T // 2, T])
    elif method == "CEM":
        second = ("algo.elite_frac", [0.05, 0.2, 0.5])
    else:
        lr = spec["algo"].get("lr", 1.0)
        second = ("algo.lr", [round(lr / 10, 6), lr, 10 * lr])
    extra = lambda v: []
    if second[0] == "algo.elite_frac":
        extra = lambda v: ["algo.elite=0"]
    elif second[0] == "algo.delta":
        # keep delta - gamma as in the method's set-up, so that gamma < delta everywhere
        a = spec["algo"]
        gap = a.get("delta", 0.99) - a.get("gamma", 0.95)
        extra = lambda v: [f"algo.gamma={round(v - gap, 6)}"]
    points = [[f"algo.sigma={json.dumps(s)}", f"{second[0]}={json.dumps(v)}"] + extra(v)
              for s in sigmas for v in second[1]]
    return ["sigma factor", second[0]], points, [list(SIGMA_FACTORS), second[1]]


def primitive_optimum() -> float:
    """The movement primitive's best deterministic return, by gradient ascent (Adam) from
    several starts: the return is smooth in theta when ``noise = 0``."""
    import jax
    import jax.numpy as jnp
    import optax

    from mcem_jax.experiments.registry import get_env, get_policy

    env = get_env("movement_primitive")
    policy, p = get_policy(env), env.make_params()

    def J(theta):
        state, obs = env.reset(jax.random.key(0), p)

        def body(c, _):
            s, o = c
            s, o, r, _ = env.step_noise(s, policy.apply(theta, o), 0.0, p)
            return (s, o), r[0]
        return jnp.sum(jax.lax.scan(body, (state, obs), None, length=100)[1])

    grad = jax.jit(jax.value_and_grad(J))
    opt = optax.adam(0.05)
    best = -np.inf
    for seed in range(5):
        theta = jax.random.normal(jax.random.key(seed), (policy.n_params,))
        st = opt.init(theta)
        for _ in range(3000):
            v, g = grad(theta)
            up, st = opt.update(-g, st)
            theta = optax.apply_updates(theta, up)
        best = max(best, float(J(theta)))
    return best


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small profile (a few minutes)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds of each result (10; quick 4)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--only", nargs="*", choices=list(PROBLEMS))
    ap.add_argument("--iterations", type=int, help="every problem's iterations (a smoke test)")
    ap.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS),
                    help="run only these parts of each problem, keeping the others' results "
                         "from OUT/ablations_results.json")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite the pages from OUT/ablations_results.json")
    args = ap.parse_args()
    if args.page_only:
        write_pages(json.loads((args.out / "ablations_results.json").read_text()), args.out)
        return
    seeds = args.seeds or (4 if args.quick else 10)
    names = args.only or (QUICK if args.quick else list(PROBLEMS))
    (args.out / "img").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    opt = {k: v["J"] for k, v in load_optimum(ROOT / "docs").items()}
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command="python scripts/mcem_ablations.py" + (" --quick" if args.quick else "")
                  + (f" --seeds {args.seeds}" if args.seeds else "")
                  + (f" --only {' '.join(repr(n) for n in args.only)}" if args.only else "")
                  + (f" --iterations {args.iterations}" if args.iterations else "")
                  + (f" --sections {' '.join(args.sections)}"
                     if list(args.sections) != list(SECTIONS) else ""),
                  seeds=seeds, tune_seeds=TUNE_SEEDS, problems={})
    path = args.out / "ablations_results.json"
    prev = json.loads(path.read_text()) if path.is_file() else None
    stamp = {k: report[k] for k in ("commit", "date", "command")}
    if "ablations" not in args.sections:    # checked before anything trains
        for name in names:
            if not (prev or {}).get("problems", {}).get(name, {}).get("ablations"):
                print(f"mcem_ablations.py: error: --sections without ablations needs {name!r}'s "
                      f"ablations in {path}; run them first", file=sys.stderr)
                sys.exit(2)
    for name in names:
        old = (prev or {}).get("problems", {}).get(name)
        if old and {k: old.get("made_by", {}).get(k) for k in ("commit", "command")} == {
                k: stamp[k] for k in ("commit", "command")}:
            print(f"{name}: kept from the interrupted run of this command", flush=True)
            report["problems"][name] = old
            continue
        t_problem = time.perf_counter()
        problem = PROBLEMS[name]()
        its = args.iterations or (problem["quick_iterations"] if args.quick
                                  else problem["iterations"])
        jstar = opt.get(problem["jstar"])
        if problem["jstar"] == "movement primitive":
            jstar = primitive_optimum()
        n = min(seeds, problem.get("seeds", seeds))
        block = dict(iterations=its, jstar=jstar, seeds=n, ablations={}, tuning={})
        # -- ablations: MCEM one piece at a time, PoWER beside, on the same seeds
        if "ablations" in args.sections:
            runs = [runs_of(problem, "MCEM", extra, its, n) for extra in ABLATIONS.values()]
            runs.append(runs_of(problem, "PoWER", [], its, n))
            results, _ = train_grouped(runs, progress=False)
            for label, res in zip(list(ABLATIONS) + ["PoWER"], results):
                block["ablations"][label] = summary(res)
                print(f"{name}: {label}: {block['ablations'][label]['final_mean']:.2f} +- "
                      f"{block['ablations'][label]['final_sd']:.2f}", flush=True)
        else:   # kept from the results on disk, with what made them
            block["ablations"] = old["ablations"]
            block["ablations_made_by"] = old.get("ablations_made_by", old.get("made_by"))
            block["seeds"] = old["seeds"]
        # -- equal tuning budgets
        if problem["tune"] and "tuning" in args.sections:
            for method in problem["methods"]:
                axes, points, values = tune_grid(problem, method)
                pruns = [runs_of(problem, method, p, its, TUNE_SEEDS, seed=1000)
                         for p in points]
                pres, _ = train_grouped(pruns, progress=False)
                finals = [float(r["eval_return"][:, -1].mean()) for r in pres]
                best = int(np.argmax(finals))
                final_runs = [runs_of(problem, method, [], its, seeds),
                              runs_of(problem, method, points[best], its, seeds)]
                fres, _ = train_grouped(final_runs, progress=False)
                block["tuning"][method] = dict(
                    axes=axes, values=values, grid=np.reshape(finals, (3, 3)).tolist(),
                    best=points[best], best_at=[best // 3, best % 3],
                    default=summary(fres[0]), tuned=summary(fres[1]))
                print(f"{name}: {method}: default {block['tuning'][method]['default']['final_mean']:.2f}"
                      f", tuned {block['tuning'][method]['tuned']['final_mean']:.2f} at "
                      f"{points[best]}", flush=True)
        block["made_by"] = dict(stamp, wall_s=time.perf_counter() - t_problem)
        report["problems"][name] = block
        report["wall_s"] = time.perf_counter() - t0
        # after every problem, merged with the problems of earlier runs: an interrupted run
        # loses at most the problem it was on, and rerunning the command resumes
        merged = {**(prev or {}).get("problems", {}), **report["problems"]}
        write_pages({**report, "problems": {k: merged[k] for k in PROBLEMS if k in merged}},
                    args.out)


def pm(r) -> str:
    return f"{r['final_mean']:.2f} +- {r['final_sd']:.2f}"


def verdicts(report) -> list[str]:
    """What costs MCEM where: each ablation's change of MCEM's final return, against the two
    standard errors of the difference (the variants share their seeds)."""
    out = []
    for name, block in report["problems"].items():
        n = block.get("seeds", report["seeds"])
        ab = block["ablations"]
        base = ab["MCEM"]
        for label in list(ABLATIONS)[1:]:
            r = ab[label]
            diff = r["final_mean"] - base["final_mean"]
            se = np.sqrt((r["final_sd"] ** 2 + base["final_sd"] ** 2) / n)
            if abs(diff) > 2 * se:
                word = "helps" if diff > 0 else "hurts"
                out.append(f"- {name}: {label} {word} MCEM by {diff:+.2f} ({pm(base)} -> "
                           f"{pm(r)}, {n} seeds)")
        gap = ab["PoWER"]["final_mean"] - base["final_mean"]
        out.append(f"- {name}: PoWER {'ahead of' if gap > 0 else 'behind'} MCEM by "
                   f"{abs(gap):.2f} ({pm(ab['PoWER'])} vs {pm(base)})")
        tuned = block.get("tuning") or {}
        if tuned:
            order = sorted(tuned, key=lambda m: -tuned[m]["tuned"]["final_mean"])
            out.append(f"- {name}, each method tuned on 9 points, {report['seeds']} seeds at "
                       "its best: " + ", ".join(f"{m} {pm(tuned[m]['tuned'])}" for m in order))
    return out


START, END = "<!-- ablations:start -->", "<!-- ablations:end -->"


def findings(report: dict) -> str:
    """The generated block of docs/ablations.md: each problem's verdict lines."""
    return "\n".join([START, f"<!-- generated by `{report['command']}` (commit "
                      f"{report['commit']}, {report['date']}); `python scripts/mcem_ablations.py "
                      "--page-only` rewrites it from docs/ablations_results.json -->", ""]
                     + verdicts(report) + ["", END])


def with_findings(text: str, report: dict) -> str:
    """``text`` with its block between the markers replaced by :func:`findings`."""
    i, j = text.index(START), text.index(END) + len(END)
    return text[:i] + findings(report) + text[j:]


def write_pages(report: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = ["# MCEM's pieces, one at a time, and every method tuned on an equal budget "
             "(generated)", "",
             f"`{report['command']}`; commit {report['commit']}, {report['machine']}, "
             f"{report['date']}, {report['wall_s']:.0f} s. Final return of the deterministic "
             f"policy, mean +- sd over {report['seeds']} seeds; '/ J*' the fraction of the "
             f"problem's optimum where it is known. Tuning: 9 points a method, "
             f"{report['tune_seeds']} seeds each (other seeds than the results'), the best "
             f"then run on {report['seeds']} seeds.", "", "## What changes MCEM's result", "",
             "A piece is listed where switching it moves MCEM's final return by more than two "
             "standard errors of the difference.", ""]
    lines += verdicts(report) + [""]
    for name, block in report["problems"].items():
        js = block["jstar"]
        frac = lambda r: f" | {r['final_mean'] / js:.3f}" if js else " | "
        made = block.get("made_by")
        by = (f" Made by `{made['command']}` at commit {made['commit']} ({made['date']}, "
              f"{made['wall_s']:.0f} s)." if made and made["command"] != report["command"]
              else "")
        ab_made = block.get("ablations_made_by")
        if ab_made:
            by += (f" Its ablations made by `{ab_made['command']}` at commit "
                   f"{ab_made['commit']} ({ab_made['date']}, {ab_made['wall_s']:.0f} s).")
        lines += [f"## {name}", "", f"{block['iterations']} iterations, {block['seeds']} seeds"
                  + (f"; J* = {js:.2f}" if js else "") + "." + by, "",
                  "| variant | start | final | / J* |", "|---|---|---|---|"]
        for label, r in block["ablations"].items():
            lines.append(f"| {label} | {r['start']:.2f} | {pm(r)}{frac(r)} |")
        lines.append("")
        if block["tuning"]:
            lines += [f"Each method at its defaults and at its best of the 9 points, "
                      f"{report['seeds']} seeds each:", "",
                      "| method | default | tuned | tuned at (* on the grid's edge) | "
                      "/ J* (tuned) |", "|---|---|---|---|---|"]
            for method, t in block["tuning"].items():
                i, j = t["best_at"]
                edge = lambda k: "*" if k != 1 else ""
                at = (f"sigma x{t['values'][0][i]}{edge(i)}, "
                      f"{t['axes'][1].split('.')[-1]} {t['values'][1][j]}{edge(j)}")
                lines.append(f"| {method} | {pm(t['default'])} | {pm(t['tuned'])} | {at}"
                             f"{frac(t['tuned'])} |")
            lines.append("")
            slug = name.replace(" ", "_").replace(".", "")
            img = f"img/ablations_{slug}.png"
            fig, axs = plt.subplots(1, len(block["tuning"]),
                                    figsize=(3.2 * len(block["tuning"]), 3), squeeze=False)
            for ax, (method, t) in zip(axs[0], block["tuning"].items()):
                g = np.asarray(t["grid"])
                im = ax.imshow(g, origin="lower", cmap="viridis")
                ax.set_xticks(range(3), [str(v) for v in t["values"][1]])
                ax.set_yticks(range(3), [str(v) for v in t["values"][0]])
                ax.set_xlabel(t["axes"][1].split(".")[-1])
                ax.set_ylabel("sigma x")
                ax.set_title(method)
                for i in range(3):
                    for j in range(3):
                        ax.text(j, i, f"{g[i, j]:.3g}", ha="center", va="center", color="w",
                                fontsize=8)
                fig.colorbar(im, ax=ax, shrink=0.8)
            fig.suptitle(f"{name}: final return over the 9 tuning points")
            fig.tight_layout()
            with atomic(out / img, "wb") as f:
                fig.savefig(f, format="png", dpi=90)
            plt.close(fig)
            lines += [f"![{name}]({img})", ""]
    write_text(out / "ablations_results.md", "\n".join(lines))
    with atomic(out / "ablations_results.json") as f:
        json.dump(report, f, indent=1)
    page = out / "ablations.md"
    if page.is_file():
        write_text(page, with_findings(page.read_text(), report))
    print(f"wrote {out / 'ablations_results.md'}, .json in {report['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
