"""MCEM and PoWER against policy gradients, finite differences and CEM on the synthetic problem.

    python scripts/compare_methods.py [--seeds 10] [--iterations 100] [--out docs]

On the synthetic problem at each noise level (0.003, 0.01, 0.03), from theta0 = [0, 0], 50
rollouts per iteration, 100 iterations:

* MCEM and PoWER, plain and with their accelerations (line search, best 2), and MCEM with
  exploration drawn once per rollout (as CEM's is), which have no learning rate; MCEM and
  PoWER with the KL-bounded weighting at its documented defaults (``algo.kl_bound`` 2 and 1),
  episodic REPS and MORE at their defaults (nothing chosen);
* REINFORCE, G(PO)MDP, eNAC and finite differences with SGD and with Adam (optax). For each,
  a learning-rate sweep over ``LR_GRID`` (one compiled program: the rate is traced), the best
  rate by final return, then that rate and 0.3x and 3x of it (one more program). The noise
  levels are traced too, so each method is two compiled programs in all;
* the black-box methods: CEM (population 50, the best 5, ``alpha`` 0.7) and evosax's CMA-ES,
  SNES and Open-ES (population 50), each with its initial std chosen from
  ``SIGMA_FACTORS`` x the base std (1 here) by final return, as the gradient methods' rate
  is; Open-ES's sgd rate is chosen with it from ``OPEN_ES_LR``.

And on RobBa (analytic model), from the detuned LQR start, 20 rollouts per iteration of 200
steps, 15 iterations, exploration once per rollout with half the starting gains as std: MCEM
and PoWER with rollout reuse (20), the black-box methods (CEM: the best 4 of 20; the std
rule from the base std [17, 1.2, 6, 0.45]) and the gradient methods as above.

The return is the deterministic policy's (synthetic: 10 rollouts of 100 steps; RobBa: 5 of
200), the learning curves are against rollouts used. The script writes ``OUT/comparison_results.md`` (one table per noise
level: rollouts until a seed first reaches 90% of the best mean return any method reached,
final return, the sensitivity to the learning rate), ``OUT/comparison_results.json`` and
``OUT/img/compare_methods.png``.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np
from optimum import load as load_optimum
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import atomic, write_text
from mcem_jax.training.loop import train_batch, train_grouped

ROOT = Path(__file__).resolve().parents[1]
NOISES = [0.003, 0.01, 0.03]
# half-decade grids; a best rate on a grid's edge is reported as such
LR_GRID = {"sgd": [round(10.0 ** (k / 2), 6) for k in range(-10, 3)],      # 1e-5 .. 10
           "adam": [round(10.0 ** (k / 2), 6) for k in range(-6, 3)]}      # 1e-3 .. 10
GRADIENT = ["reinforce", "gpomdp", "enac", "fd"]
EM = {  # label -> overrides
    "MCEM": ['algo.name="mcem"'],
    "MCEM + line search + best 2": ['algo.name="mcem"', 'algo.line_search="sequential"',
                                    "algo.elite=2"],
    "MCEM, exploration per rollout": ['algo.name="mcem"', 'algo.exploration="episode"'],
    "PoWER": ['algo.name="power"'],
    "PoWER + line search + best 2": ['algo.name="power"', 'algo.line_search="sequential"',
                                     "algo.elite=2"],
    # the KL-bounded weighting at its documented default, and the methods built on it
    "MCEM, kl_bound 2": ['algo.name="mcem"', "algo.kl_bound=2.0"],
    "PoWER, kl_bound 1": ['algo.name="power"', "algo.kl_bound=1.0"],
    "REPS": ['algo.name="reps"'],
    "MORE": ['algo.name="more"'],
}
# black-box methods: the initial std (algo.sigma, traced) from SIGMA_FACTORS x the problem's
# base std, the best by final return, as the gradient methods' rate; Open-ES's sgd rate too
SIGMA_FACTORS = [0.25, 0.5, 1.0, 2.0, 5.0]
OPEN_ES_LR = [0.1, 0.3, 1.0, 3.0]
BLACKBOX = {
    "CEM": ['algo.name="cem"', "algo.elite=5", "algo.cem_alpha=0.7"],
    "CMA-ES (evosax)": ['algo.name="evosax:CMA_ES"'],
    "SNES (evosax)": ['algo.name="evosax:SNES"'],
    "Open-ES (evosax)": ['algo.name="evosax:Open_ES"'],
}


def base(noise: float, iterations: int, seeds: int) -> dict:
    return {"env": {"name": "synthetic", "noise": noise}, "policy": {"theta0": [0.0, 0.0]},
            "algo": {"rollouts": 50, "H": 100},
            "train": {"iterations": iterations, "seeds": seeds, "eval_rollouts": 10,
                      "eval_steps": 100}}


def final(res) -> np.ndarray:
    return res["eval_return"][:, -1]


def rollouts_to(res, level: float):
    """Per seed: rollouts used when the return first reaches ``level`` (NaN if never)."""
    y, used = res["eval_return"], res["rollouts"]
    out = []
    for s in range(y.shape[0]):
        hit = np.nonzero(y[s] >= level)[0]
        out.append(float(used[s, hit[0]]) if hit.size else np.nan)
    return np.asarray(out)


ROBBA_EM = {
    "MCEM + reuse": ['algo.name="mcem"', "algo.T_max=200", "algo.gamma=0.99",
                     "algo.delta=0.999", "algo.reuse=20", 'algo.exploration="episode"'],
    "PoWER + reuse": ['algo.name="power"', "algo.reuse=20", 'algo.exploration="episode"'],
    "MCEM + reuse, kl_bound 2": ['algo.name="mcem"', "algo.T_max=200", "algo.gamma=0.99",
                                 "algo.delta=0.999", "algo.reuse=20",
                                 'algo.exploration="episode"', "algo.kl_bound=2.0"],
    "PoWER + reuse, kl_bound 1": ['algo.name="power"', "algo.reuse=20",
                                  'algo.exploration="episode"', "algo.kl_bound=1.0"],
    "REPS": ['algo.name="reps"'],
    "MORE": ['algo.name="more"'],
}
ROBBA_BLACKBOX = dict(BLACKBOX, CEM=['algo.name="cem"', "algo.elite=4", "algo.cem_alpha=0.7"])


def robba_base(iterations: int, seeds: int) -> dict:
    return {"env": {"name": "robba"},
            "algo": {"rollouts": 20, "H": 200, "sigma": [17.0, 1.2, 6.0, 0.45]},
            "train": {"iterations": iterations, "seeds": seeds, "eval_rollouts": 5,
                      "eval_steps": 200}}


def compare(cfgs: dict, em: dict, fd_sigma: str | None, grad_extra: list[str] = (),
            blackbox: dict | None = None, sigma0: dict | None = None):
    """Every method at every level of ``cfgs`` (``{level: base config}``; the levels differ
    only in traced values, so each method is one program per step). Returns
    ``{level: {label: entry}}``."""
    levels = list(cfgs)
    entries = {lv: {} for lv in levels}
    blackbox = blackbox or {}
    for label, sets in em.items():
        for lv, res in zip(levels, train_batch([load_runs(cfgs[lv], sets)[0] for lv in levels],
                                               progress=False)):
            entries[lv][label] = dict(result=res, lr=None)
        print(f"{label}: " + ", ".join(f"{lv}: {final(entries[lv][label]['result']).mean():.2f}"
                                       for lv in levels), flush=True)
    for label, sets in blackbox.items():
        lrs = OPEN_ES_LR if "Open_ES" in sets[0] else [None]
        scaled = lambda lv, f, lr: load_runs(cfgs[lv], sets + [
            f"algo.sigma={json.dumps((f * np.asarray(sigma0[lv])).tolist())}"]
            + ([f"algo.lr={lr}"] if lr else []))[0]
        grid = [(f, lr) for lr in lrs for f in SIGMA_FACTORS]
        runs = [scaled(lv, f, lr) for lv in levels for f, lr in grid]
        results = iter(train_grouped(runs, progress=False)[0])
        for lv in levels:
            res = [next(results) for _ in grid]
            finals = [float(final(r).mean()) for r in res]
            b = int(np.nanargmax(finals))
            f, lr = grid[b]
            name = f"sigma x{f:g}" + (f", lr {lr:g}" if lr else "")
            entries[lv][label] = dict(result=res[b], lr=None, setting=name,
                                      sweep={(f"x{g:g}" + (f", lr {r:g}" if r else "")): v
                                             for (g, r), v in zip(grid, finals)},
                                      edge=f in (SIGMA_FACTORS[0], SIGMA_FACTORS[-1]))
            print(f"{lv}: {label}: best {name} -> {finals[b]:.2f}", flush=True)
    for method in GRADIENT:
        for opt in ("sgd", "adam"):
            sets = [f'algo.name="{method}"', f'algo.optimizer="{opt}"']
            sets += list(grad_extra) if method != "fd" else []    # fd does not explore
            if method == "fd" and fd_sigma:
                sets.append(f"algo.sigma={fd_sigma}")  # perturbation size, the same for every rate
            grid = LR_GRID[opt]
            runs = [load_runs(cfgs[lv], sets + [f"algo.lr={lr}"])[0] for lv in levels for lr in grid]
            sweep = iter(train_batch(runs, progress=False))
            finals = {lv: [float(final(next(sweep)).mean()) for _ in grid] for lv in levels}
            best = {lv: grid[int(np.nanargmax(finals[lv]))] for lv in levels}
            near = [load_runs(cfgs[lv], sets + [f"algo.lr={f * best[lv]}"])[0]
                    for lv in levels for f in (0.3, 1.0, 3.0)]
            near_res = iter(train_batch(near, progress=False))
            label = f"{method} ({opt})"
            for lv in levels:
                low, mid, high = next(near_res), next(near_res), next(near_res)
                edge = best[lv] in (grid[0], grid[-1])
                entries[lv][label] = dict(result=mid, lr=best[lv], sweep=dict(zip(grid, finals[lv])),
                                          low=float(final(low).mean()),
                                          high=float(final(high).mean()), edge=edge)
                print(f"{lv}: {label}: best lr {best[lv]:g} -> {final(mid).mean():.2f}; "
                      f"0.3x {entries[lv][label]['low']:.2f}, 3x {entries[lv][label]['high']:.2f}",
                      flush=True)
    return entries


def summarise(entries) -> dict:
    best_any = max(float(e["result"]["eval_return"].mean(0).max()) for e in entries.values())
    level = 0.9 * best_any
    rows = {}
    for label, e in entries.items():
        res = e["result"]
        hit = rollouts_to(res, level)
        y = final(res)
        rows[label] = dict(lr=e["lr"], final_mean=float(y.mean()), final_sd=float(y.std()),
                           reached=int(np.sum(~np.isnan(hit))),
                           median_rollouts_to_90=(float(np.nanmedian(hit))
                                                  if np.any(~np.isnan(hit)) else None),
                           low=e.get("low"), high=e.get("high"), sweep=e.get("sweep"),
                           setting=e.get("setting"),
                           edge=e.get("edge", False))
    return dict(best_any=best_any, level=level, methods=rows)


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--robba-iterations", type=int, default=15)
    ap.add_argument("--only", choices=["synthetic", "robba"], help="one problem only")
    ap.add_argument("--out", default=str(ROOT / "docs"))
    ap.add_argument("--plot-only", action="store_true",
                    help="redraw the figure from OUT/comparison_curves.npz, no training")
    ap.add_argument("--page", default=str(ROOT / "docs" / "comparison.md"),
                    help="the docs page whose generated summary block is rewritten (with the "
                    "default --out; 'none': leave it)")
    ap.add_argument("--page-only", action="store_true",
                    help="rewrite the page's block (and comparison_results.md) from "
                    "OUT/comparison_results.json and OUT/optimum.json, no training")
    args = ap.parse_args()
    out = Path(args.out)
    if args.page_only:
        report = json.loads((out / "comparison_results.json").read_text())
        write_markdown(report, out / "comparison_results.md", optimum(out))
        update_page(Path(args.page), report, optimum(out))
        return
    (out / "img").mkdir(parents=True, exist_ok=True)
    if args.plot_only:
        if not (out / "comparison_curves.npz").is_file():
            raise SystemExit(f"--plot-only: no {out / 'comparison_curves.npz'}; run the "
                             "comparison once first")
        saved = np.load(out / "comparison_curves.npz")
        curves: dict = {}
        for name in saved.files:
            lv, label, key = name.split("|")
            curves.setdefault(lv, {}).setdefault(label, {})[key] = saved[name]
        plot(curves, out / "img" / "compare_methods.png")
        return
    t0 = time.perf_counter()
    report = {"commit": git_commit(), "machine": machine(), "date": time.strftime("%Y-%m-%d"),
              "command": f"python scripts/compare_methods.py --seeds {args.seeds} "
                         f"--iterations {args.iterations} --robba-iterations "
                         f"{args.robba_iterations}" + (f" --only {args.only}" if args.only else ""),
              "noise": {}}
    curves = {}
    if args.only in (None, "synthetic"):
        cfgs = {f"noise {n}": base(n, args.iterations, args.seeds) for n in NOISES}
        for lv, ent in compare(cfgs, EM, "0.5", blackbox=BLACKBOX,
                               sigma0={lv: 1.0 for lv in cfgs}).items():
            report["noise"][lv] = summarise(ent)
            curves[lv] = {label: e["result"] for label, e in ent.items()}
    if args.only in (None, "robba"):
        cfgs = {"RobBa": robba_base(args.robba_iterations, args.seeds)}
        sigma0 = {"RobBa": cfgs["RobBa"]["algo"]["sigma"]}
        for lv, ent in compare(cfgs, ROBBA_EM, None, ['algo.exploration="episode"'],
                               blackbox=ROBBA_BLACKBOX, sigma0=sigma0).items():
            report["noise"][lv] = summarise(ent)
            curves[lv] = {label: e["result"] for label, e in ent.items()}
    if args.only and (out / "comparison_results.json").is_file():
        # one problem rerun: the other's rows and curves are kept as they were measured
        old = json.loads((out / "comparison_results.json").read_text())
        report["kept"] = {lv: old.get("kept", {}).get(lv, {k: old[k] for k in ("commit", "date")})
                          for lv in old["noise"] if lv not in report["noise"]}
        report["noise"] = {**{lv: old["noise"][lv] for lv in report["kept"]}, **report["noise"]}
        if (out / "comparison_curves.npz").is_file():
            kept = {}
            with np.load(out / "comparison_curves.npz") as z:
                for name in z.files:
                    lv, label, key = name.split("|")
                    if lv in report["kept"]:
                        kept.setdefault(lv, {}).setdefault(label, {})[key] = z[name]
            curves = {**kept, **curves}
    for lv, block in report["noise"].items():
        for label, r in block["methods"].items():
            print(f"{lv}: {label:<32s} final {r['final_mean']:7.2f} +- {r['final_sd']:5.2f}; "
                  f"{r['reached']} seeds reach {block['level']:.1f}", flush=True)
    report["wall_s"] = time.perf_counter() - t0
    write_text(out / "comparison_results.json", json.dumps(report, indent=1))
    np.savez_compressed(out / "comparison_curves.npz", **{
        f"{lv}|{label}|{key}": np.asarray(res[key])
        for lv, ent in curves.items() for label, res in ent.items()
        for key in ("eval_return", "rollouts")})
    write_markdown(report, out / "comparison_results.md", optimum(out))
    plot(curves, out / "img" / "compare_methods.png")
    if args.page != "none" and out.resolve() == (ROOT / "docs").resolve():
        update_page(Path(args.page), report, optimum(out))
    print(f"wrote {out / 'comparison_results.md'}, .json, img/compare_methods.png "
          f"in {report['wall_s']:.0f} s")


def optimum(out: Path) -> dict:
    """``{"noise 0.003": J*, ...}`` from ``scripts/optimum.py``'s ``optimum.json`` ({} if absent)."""
    return {name: r["J"] for name, r in load_optimum(out).items()}


def of_jstar(r, J) -> str:
    return "-" if J is None else f"{r['final_mean'] / J:.3f}"


def write_markdown(report, path: Path, jstar: dict) -> None:
    seeds = re.search(r"--seeds (\d+)", report["command"]).group(1)
    lines = ["# MCEM and PoWER against gradient and black-box methods (generated)", "",
             f"`{report['command']}`; commit {report['commit']}, {report['machine']}, "
             f"{report['date']}, {report['wall_s']:.0f} s. Synthetic problem from theta0 = "
             "[0, 0], 50 rollouts per iteration, deterministic return of 10 rollouts x 100 "
             f"steps, {seeds} seeds. Gradient methods at their best learning rate of the "
             "sweep; 'at 0.3x / 3x' is the final return with that rate scaled. Black-box "
             "methods (CEM, evosax's CMA-ES, SNES, Open-ES) at their best initial std of the "
             "sweep (a multiple of the base std: 1 on the synthetic problem, [17, 1.2, 6, 0.45] "
             "on RobBa), Open-ES also at its best sgd rate. '/ J*': the final mean return as a "
             "fraction of the setting's optimum (`scripts/optimum.py`, optimum.md).", ""]
    if report.get("kept"):
        lines += ["Kept from an earlier run (this one reran the other problem): " + "; ".join(
            f"{lv} (commit {k['commit']}, {k['date']})" for lv, k in report["kept"].items())
            + ".", ""]
    for noise, block in report["noise"].items():
        J = jstar.get(noise)
        lines += [f"## {noise}", "",
                  f"Best mean return any method reached: {block['best_any']:.2f}; the 90% level: "
                  f"{block['level']:.2f}" + (f"; J* = {J:.2f}." if J is not None else "."), "",
                  "| method | learning rate / initial std | final return (mean +- sd) | / J* | "
                  "seeds reaching 90% | median rollouts to 90% | final at 0.3x / 3x the rate |",
                  "|---|---|---|---|---|---|---|"]
        for label, r in block["methods"].items():
            lr = (f"{r['lr']:g}" if r["lr"] is not None else r.get("setting") or "none")
            lr += " (grid's edge)" if r.get("edge") else ""
            to = (f"{r['median_rollouts_to_90']:.0f}" if r["median_rollouts_to_90"] is not None
                  else "never")
            sens = f"{r['low']:.2f} / {r['high']:.2f}" if r["low"] is not None else ""
            lines.append(f"| {label} | {lr} | {r['final_mean']:.2f} +- {r['final_sd']:.2f} | "
                         f"{of_jstar(r, J)} | {r['reached']} | {to} | {sens} |")
        lines.append("")
        lines.append("Sweeps (final mean return per learning rate, or per initial std as a "
                     "multiple of the base std):")
        lines.append("")
        for label, r in block["methods"].items():
            if r["sweep"]:
                lines.append(f"- {label}: " + ", ".join(
                    f"{lr if isinstance(lr, str) else format(lr, 'g')}: {v:.2f}"
                    for lr, v in r["sweep"].items()))
        lines.append("")
    with atomic(path) as f:
        f.write("\n".join(lines))


PAGE_START, PAGE_END = "<!-- compare_methods:start -->", "<!-- compare_methods:end -->"


def page_block(report, jstar: dict) -> str:
    """docs/comparison.md's summary: final return (mean over seeds), its fraction of J* and
    rollouts to 90% of the best, per method and problem, from the report (so no number there
    is typed by hand)."""
    blocks = report["noise"]
    synthetic = [lv for lv in blocks if lv.startswith("noise")]
    lines = [PAGE_START,
             f"<!-- generated by `{report['command']}` (commit {report['commit']}, "
             f"{report['date']}); rerun `python scripts/compare_methods.py --page-only` to "
             "rewrite it from docs/comparison_results.json and docs/optimum.json -->", ""]
    fmt = lambda r: (f"{r['final_mean']:.1f}", "never" if r["median_rollouts_to_90"] is None
                     else f"{r['median_rollouts_to_90']:.0f}")
    def setting(r):
        return f"lr {r['lr']:g}" if r["lr"] is not None else (r.get("setting") or "")
    if synthetic:
        names = " / ".join(lv.replace("noise ", "") for lv in synthetic)
        lines += [f"| method (noise {names}) | final return | fraction of J* | rollouts to 90% | "
                  "chosen setting |", "|---|---|---|---|---|"]
        for label in blocks[synthetic[0]]["methods"]:
            rows = [blocks[lv]["methods"][label] for lv in synthetic]
            finals = " / ".join(fmt(r)[0] for r in rows)
            fracs = " / ".join(of_jstar(r, jstar.get(lv)) for r, lv in zip(rows, synthetic))
            to = " / ".join(fmt(r)[1] for r in rows)
            chosen = [setting(r) for r in rows]
            lines.append(f"| {label} | {finals} | {fracs} | {to} | "
                         f"{' / '.join(chosen) if any(chosen) else 'none to choose'} |")
        lines.append("")
    for lv in [lv for lv in blocks if lv not in synthetic]:
        lines += [f"{lv}:", "", "| method | final return (mean +- sd) | rollouts to 90% | "
                  "chosen setting |", "|---|---|---|---|"]
        for label, r in blocks[lv]["methods"].items():
            lines.append(f"| {label} | {r['final_mean']:.1f} +- {r['final_sd']:.1f} | "
                         f"{fmt(r)[1]} | {setting(r) or 'none to choose'} |")
        lines.append("")
    lines += weighting_verdicts(blocks)
    lines.append(PAGE_END)
    return "\n".join(lines)


# (tuned row, the same method at its documented kl_bound) per problem
KL_PAIRS = {"synthetic": (("MCEM", "MCEM, kl_bound 2"), ("PoWER", "PoWER, kl_bound 1")),
            "RobBa": (("MCEM + reuse", "MCEM + reuse, kl_bound 2"),
                      ("PoWER + reuse", "PoWER + reuse, kl_bound 1"))}
EM_FAMILY = ("MCEM, kl_bound 2", "PoWER, kl_bound 1", "MCEM + reuse, kl_bound 2",
             "PoWER + reuse, kl_bound 1", "REPS", "MORE")


def weighting_verdicts(blocks) -> list[str]:
    """The KL-bounded weighting's two checks per setting, as sentences: each method at its
    documented kl_bound against its tuned row's mean minus sd, and the best EM-family method
    at defaults against the best black-box method (within one of its sd or above)."""
    out = ["The KL-bounded weighting at its documented defaults (`kl_bound` 1 for PoWER and "
           "REPS, 2 for MCEM), nothing else changed:", ""]
    for lv, block in blocks.items():
        ms = block["methods"]
        pairs = KL_PAIRS["RobBa" if lv == "RobBa" else "synthetic"]
        if not all(a in ms and b in ms for a, b in pairs):
            continue
        cells = []
        for tuned, kl in pairs:
            floor = ms[tuned]["final_mean"] - ms[tuned]["final_sd"]
            got = ms[kl]["final_mean"]
            cells.append(f"{kl} {got:.1f} against {tuned}'s mean - sd {floor:.1f}: "
                         + ("reached" if got >= floor else f"**missed by {floor - got:.1f}**"))
        em = max((m for m in EM_FAMILY if m in ms), key=lambda m: ms[m]["final_mean"])
        bb = max((m for m in BLACKBOX if m in ms), key=lambda m: ms[m]["final_mean"])
        gap = ms[bb]["final_mean"] - ms[em]["final_mean"]
        verdict = ("above it" if gap <= 0 else "within its sd" if gap <= ms[bb]["final_sd"]
                   else f"**below it by {gap:.1f}, more than its sd {ms[bb]['final_sd']:.1f}**")
        cells.append(f"best EM-family {em} {ms[em]['final_mean']:.1f} against {bb} "
                     f"{ms[bb]['final_mean']:.1f}: {verdict}")
        out.append(f"- {lv}: " + "; ".join(cells) + ".")
    return out + [""]


def update_page(path: Path, report, jstar: dict) -> None:
    text = path.read_text()
    if PAGE_START not in text or PAGE_END not in text:
        raise SystemExit(f"{path}: no {PAGE_START} ... {PAGE_END} block to rewrite")
    head, rest = text.split(PAGE_START, 1)
    tail = rest.split(PAGE_END, 1)[1]
    with atomic(path) as f:
        f.write(head + page_block(report, jstar) + tail)


def plot(curves, path: Path) -> None:
    from mcem_jax.experiments.plots import _save, plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 4.4), sharey=False,
                             squeeze=False)
    colors = plt.get_cmap("tab20").colors
    for ax, (noise, entries) in zip(axes[0], curves.items()):
        for c, (label, res) in zip(colors, entries.items()):
            y = np.asarray(res["eval_return"], float)
            x = np.mean(res["rollouts"], 0)
            style = "-" if label.startswith(("MCEM", "PoWER")) else (
                ":" if "CEM" in label or "evosax" in label else "--")
            ax.plot(x, y.mean(0), style, color=c, lw=1.3, label=label)
            ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), color=c, alpha=0.12,
                            lw=0)
        ax.set_title(noise, fontsize=10)
        ax.set_xlabel("rollouts used")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return of the deterministic policy")
    # one legend per set of methods: the synthetic panels share theirs, RobBa has its own
    seen = set()
    for ax, entries in zip(axes[0], curves.values()):
        labels = tuple(entries)
        if labels not in seen:
            seen.add(labels)
            ax.legend(fontsize=6, loc="lower right")
    _save(fig, path, "MCEM and PoWER (solid) against gradient methods at their best learning "
                     "rate (dashed) and black-box methods at their best initial std (dotted); "
                     "mean and sd over seeds", tight=False)


if __name__ == "__main__":
    main()
