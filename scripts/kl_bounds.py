"""How the documented ``algo.kl_bound`` defaults were chosen, and what else was tried.

    python scripts/kl_bounds.py [--seeds 10] [--out docs]

At ``compare_methods.py``'s settings (the synthetic problem at its three noise levels, 100
iterations of 50 rollouts; RobBa with reuse, 15 iterations of 20), the final return of MCEM,
PoWER and REPS over the bounds ``BOUNDS``, MCEM in both forms of the weighting. Each method's
bounds and noise levels are one compiled program (the bound is traced). Writes
``OUT/kl_bounds.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from compare_methods import NOISES, ROBBA_EM, base, robba_base
from provenance import git_commit, machine

from mcem_jax.experiments.config import load_runs
from mcem_jax.training.cache import enable_caches
from mcem_jax.training.files import write_text
from mcem_jax.training.loop import train_batch

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
SYNTHETIC = {"MCEM, step form": ['algo.name="mcem"'],
             "MCEM, episode form": ['algo.name="mcem"', 'algo.kl_form="episode"'],
             "PoWER": ['algo.name="power"'], "REPS": ['algo.name="reps"']}
ROBBA_MCEM = [s for s in ROBBA_EM["MCEM + reuse"]] + ['algo.exploration="episode"']
ROBBA = {"MCEM + reuse, step form": ROBBA_MCEM,
         "MCEM + reuse, episode form": ROBBA_MCEM + ['algo.kl_form="episode"'],
         "PoWER + reuse": ROBBA_EM["PoWER + reuse"] + ['algo.exploration="episode"']}


def table(cfgs: dict, methods: dict) -> dict:
    """``{method: {bound: {level: (mean, sd)}}}``, one ``train_batch`` per method."""
    out = {}
    for label, sets in methods.items():
        runs = [load_runs(cfg, sets + [f"algo.kl_bound={b}"])[0]
                for b in BOUNDS for cfg in cfgs.values()]
        res = iter(train_batch(runs, progress=False))
        out[label] = {}
        for b in BOUNDS:
            out[label][str(b)] = {}
            for lv in cfgs:
                f = next(res)["eval_return"][:, -1]
                out[label][str(b)][lv] = (float(f.mean()), float(f.std()))
        print(label, {b: [f"{m:.1f}" for m, _ in v.values()] for b, v in out[label].items()},
              flush=True)
    return out


def main() -> None:
    enable_caches()      # as every mcem-jax command: a rerun loads its programs
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "docs"))
    args = ap.parse_args()
    out = Path(args.out)
    t0 = time.perf_counter()
    synthetic = table({f"noise {n}": base(n, 100, args.seeds) for n in NOISES}, SYNTHETIC)
    robba = table({"RobBa": robba_base(15, args.seeds)}, ROBBA)
    report = dict(commit=git_commit(), machine=machine(), date=time.strftime("%Y-%m-%d"),
                  command=f"python scripts/kl_bounds.py --seeds {args.seeds}",
                  bounds=BOUNDS, synthetic=synthetic, robba=robba,
                  wall_s=time.perf_counter() - t0)
    write_text(out / "kl_bounds.json", json.dumps(report, indent=1))
    md = ["# The KL-bounded weighting's bound: how the defaults were chosen", "",
          f"Produced by `{report['command']}` at commit {report['commit']} on "
          f"{report['machine']}, {report['date']}, in {report['wall_s'] / 60:.1f} minutes. "
          "Final return (mean +- sd over seeds) at `compare_methods.py`'s settings; the "
          "documented defaults are 1 for the episode form (PoWER, REPS) and 2 for the step "
          "form (MCEM), chosen on the synthetic problem ([comparison](comparison.md)).", ""]
    for title, got in (("Synthetic problem (noise 0.003 / 0.01 / 0.03)", synthetic),
                       ("RobBa, with reuse", robba)):
        md += [f"## {title}", "", "| method | " + " | ".join(f"kl_bound {b:g}" for b in BOUNDS)
               + " |", "|---|" + "---|" * len(BOUNDS)]
        for label, by in got.items():
            md.append(f"| {label} | " + " | ".join(
                " / ".join(f"{m:.1f} +- {s:.1f}" for m, s in by[str(b)].values())
                for b in BOUNDS) + " |")
        md.append("")
    write_text(out / "kl_bounds.md", "\n".join(md) + "\n")


if __name__ == "__main__":
    main()
