"""The best return of the deterministic policy, J*, on each synthetic setting.

    python scripts/optimum.py [--out docs] [--se 0.05] [--quick]

``J(theta)`` is the learning curves' measure (thesis §3.1): the mean undiscounted return of
100-step rollouts of ``u_t = sigmoid(theta^T x_t) - 0.5`` without exploration, dynamics noise
on. For each setting (noise 0.003, 0.01, 0.03, and the sparse reward at noise 0.02, each read
from its thesis-figure config) the search is

1. a coarse grid over a wide box of ``theta``, widened while the best point lies on its edge;
2. three refinements: a finer grid around the best point so far, each with twice the rollouts per
   point and a box a quarter as wide;
3. the best few points of the last grid evaluated again with fresh keys and enough rollouts
   that each standard error is below ``--se``, the best of them taken as ``theta*``;
4. ``J(theta*)`` estimated a last time with fresh keys (so the choice in 3 does not bias it
   upwards), with its standard error.

It writes ``OUT/optimum.json`` (read by ``reproduce_synthetic.py`` and ``compare_methods.py``
for the "fraction of J*" columns) and ``OUT/optimum.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from provenance import git_commit, machine

from mcem_jax.core.rollout import evaluate
from mcem_jax.experiments.config import load_runs
from mcem_jax.training.files import atomic

ROOT = Path(__file__).resolve().parents[1]
# name -> the config whose environment, policy and evaluation define the setting
SETTINGS = {"noise 0.003": "fig3_1", "noise 0.01": "fig3_4", "noise 0.03": "fig3_7",
            "sparse, noise 0.02": "fig3_10"}
BOX = ((-60.0, 20.0), (-20.0, 40.0))     # the coarse box: theta_1, theta_2
CANDIDATES = 5


def load(docs: Path) -> dict[str, dict]:
    """The settings of ``docs/optimum.json`` by name (J*, its standard error, theta*, ...);
    ``{}`` if this script has not written it."""
    path = Path(docs) / "optimum.json"
    return json.loads(path.read_text())["settings"] if path.is_file() else {}


def scorer(run, steps):
    """``f(thetas (P, 2), keys (P,), n) -> (mean, sd)`` of ``n`` rollouts per point, one program."""
    env_params = jax.tree.map(jnp.asarray, run.hparams.env)

    def make(n):
        def one(args):
            theta, key = args
            _, stats = evaluate(run.env, run.policy, theta, key, env_params, n=n, T=steps)
            return jnp.mean(stats.score), jnp.std(stats.score, ddof=1)
        return jax.jit(lambda th, ks: jax.lax.map(one, (th, ks), batch_size=256))

    cache = {}

    def f(thetas, key, n):
        if n not in cache:
            cache[n] = make(n)
        thetas = jnp.asarray(thetas, jnp.float32)
        mean, sd = cache[n](thetas, jax.random.split(key, thetas.shape[0]))
        return np.asarray(mean, np.float64), np.asarray(sd, np.float64)
    return f


def grid(box, size):
    (x0, x1), (y0, y1) = box
    X, Y = np.meshgrid(np.linspace(x0, x1, size), np.linspace(y0, y1, size), indexing="ij")
    return np.stack([X.ravel(), Y.ravel()], 1)


def on_edge(point, box):
    return any(np.isclose(point[d], box[d][0]) or np.isclose(point[d], box[d][1])
               for d in range(2))


def search(run, steps, key, se, quick):
    f = scorer(run, steps)
    keys = iter(jax.random.split(key, 64))
    size, n = (21, 16) if quick else (81, 64)
    box = BOX
    for _ in range(4):                                   # 1. coarse, widened while on the edge
        pts = grid(box, size)
        mean, _ = f(pts, next(keys), n)
        best = pts[np.argmax(mean)]
        if mean.max() > 0 and not on_edge(best, box):
            break
        box = tuple((lo - (hi - lo) / 2, hi + (hi - lo) / 2) for lo, hi in box)
    coarse = dict(box=[list(b) for b in box], grid=size, rollouts=n)
    width = [(hi - lo) / (size - 1) * 4 for lo, hi in box]
    for level in range(3):                               # 2. refinements
        n *= 2
        box = tuple((best[d] - width[d], best[d] + width[d]) for d in range(2))
        pts = grid(box, 21 if quick else 41)
        mean, _ = f(pts, next(keys), n)
        best = pts[np.argmax(mean)]
        width = [w / 4 for w in width]
    top = pts[np.argsort(mean)[::-1][:CANDIDATES]]       # 3. the best few, to the target error
    m0, sd0 = f(top, next(keys), n)
    need = int(min(2 ** 20, max(n, math.ceil((sd0.max() / (0.8 * se)) ** 2))))
    m1, sd1 = f(top, next(keys), need)
    star = top[np.argmax(m1)]
    m2, sd2 = f(star[None], next(keys), need)            # 4. a fresh, unbiased estimate
    return dict(J=float(m2[0]), se=float(sd2[0] / math.sqrt(need)), theta=[float(v) for v in star],
                rollouts=need, steps=steps, coarse=coarse, final_grid_rollouts=n,
                candidates=[[float(v) for v in t] + [float(m)] for t, m in zip(top, m1)])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--se", type=float, default=0.05, help="largest standard error of J* (0.05)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="small grids (a smoke test)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}
    for k, (name, stem) in enumerate(SETTINGS.items()):
        run = load_runs(ROOT / "configs" / f"{stem}.toml")[0]
        steps = run.eval_steps
        r = search(run, steps, jax.random.fold_in(jax.random.key(args.seed), k), args.se,
                   args.quick)
        r.update(config=f"configs/{stem}.toml", noise=float(run.hparams.env.noise))
        results[name] = r
        print(f"{name}: J* = {r['J']:.3f} +- {r['se']:.3f} at theta* = "
              f"({r['theta'][0]:.2f}, {r['theta'][1]:.2f}), {r['rollouts']} rollouts", flush=True)
    cmd = "python scripts/optimum.py" + (" --quick" if args.quick else "") + \
        (f" --se {args.se}" if args.se != 0.05 else "")
    meta = dict(command=cmd, commit=git_commit(), date=time.strftime("%Y-%m-%d"),
                machine=machine(), seconds=round(time.perf_counter() - t0, 1))
    with atomic(args.out / "optimum.json") as f:
        json.dump(dict(meta=meta, settings=results), f, indent=1)
    lines = ["# J*: the best return of the deterministic policy on the synthetic problem", "",
             f"Made by `{cmd}` at commit `{meta['commit']}` on {meta['date']} ({meta['machine']}; "
             f"{meta['seconds']:.0f} s). `J(theta)` is the learning curves' measure: the mean "
             "undiscounted return of 100-step rollouts of the policy without exploration, "
             "dynamics noise on. Search: a coarse grid, three refinements around the best "
             "point, the best few points re-evaluated with fresh keys to the standard error "
             f"below {args.se}, and `J*` estimated once more, with fresh keys, at the best of "
             "those (so choosing it does not bias `J*` upwards).", "",
             "| setting | config | J* | standard error | theta* | rollouts for J* | "
             "coarse box (grid, rollouts per point) |", "|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        (x0, x1), (y0, y1) = r["coarse"]["box"]
        lines.append(f"| {name} | `{r['config']}` | {r['J']:.2f} | {r['se']:.3f} | "
                     f"({r['theta'][0]:.2f}, {r['theta'][1]:.2f}) | {r['rollouts']} | "
                     f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] ({r['coarse']['grid']}^2, "
                     f"{r['coarse']['rollouts']}) |")
    with atomic(args.out / "optimum.md") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'optimum.json'} and optimum.md in {meta['seconds']:.0f} s")


if __name__ == "__main__":
    main()
