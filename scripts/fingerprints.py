"""Fingerprints of the engine's numbers: short runs of the shipped configs (every variant),
each method family, and sessions, hashed, so a refactor can show that no number moved.

    python scripts/fingerprints.py > before.json   # on the commit before the change
    python scripts/fingerprints.py > after.json    # after it
    python scripts/fingerprints.py --compare before.json after.json

Each entry hashes the exact bytes of the final returns, thetas and counts of a run cut to a
few iterations and seeds (``train.iterations``/``train.seeds`` overridden; evaluation sizes
as the config has them), so "equal" means bit for bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# (name, config, overrides); each config's every variant is run
CASES = [
    ("synthetic", "synthetic.toml", []),
    ("fig3_2 line search", "fig3_2.toml", []),
    ("fig3_3", "fig3_3.toml", []),
    ("fig3_5", "fig3_5.toml", []),
    ("fig3_6", "fig3_6.toml", []),
    ("fig3_8", "fig3_8.toml", []),
    ("fig3_10", "fig3_10.toml", []),
    ("fig3_11", "fig3_11.toml", []),
    ("fig3_12", "fig3_12.toml", []),
    ("robba", "robba.toml", []),
    ("fig3_15", "fig3_15.toml", []),
    ("movement primitive", "movement_primitive.toml", []),
    ("helicopter", "helicopter.toml", ["train.eval_steps=300", "algo.H=300", "algo.T_max=300"]),
    ("cartpole", "cartpole.toml", ["train.eval_steps=60", "algo.H=60", "algo.T_max=60"]),
    ("enac", "synthetic.toml", ['algo.name="enac"']),
    ("cem", "synthetic.toml", ['algo.name="cem"']),
    ("fd", "synthetic.toml", ['algo.name="fd"']),
    ("CMA_ES", "synthetic.toml", ['algo.name="evosax:CMA_ES"']),
]
SHORT = ["train.iterations=3", "train.seeds=2"]


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()[:16]


def runs_of(config: str, overrides: list[str]):
    from mcem_jax.experiments.config import load_runs
    return load_runs(ROOT / "configs" / config, SHORT + overrides)


def fingerprints() -> dict:
    from mcem_jax.training.loop import train

    out = {}
    for name, config, overrides in CASES:
        try:
            runs = runs_of(config, overrides)
        except Exception as e:      # noqa: BLE001 - a case a config cannot take is reported
            out[name] = f"skipped ({type(e).__name__}: {e})"
            continue
        for run in runs:
            res = train(run, progress=False)
            out[f"{name} / {run.name}"] = digest(res["eval_return"], res["theta"],
                                                 res["rollouts"], res["env_steps"],
                                                 res["explore_return"])
    out["session fig3_2"] = session_digest()
    return out


def session_digest() -> str:
    """Three iterations of a line-search session, flown by the compiled rollouts."""
    import jax.numpy as jnp
    import tomli_w

    from mcem_jax.core.rollout import evaluate, rollouts
    from mcem_jax.experiments.session import open_session
    from mcem_jax.training.run import resolved_table

    searching = [r for r in runs_of("fig3_2.toml", [])
                 if r.config.line_search != "off" and r.method.name == "mcem"][0]
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "one.toml"
        config.write_text(tomli_w.dumps(resolved_table(searching)))
        folder = Path(tmp) / "s"
        s = open_session(folder, str(config))
        run, thetas = s.run, []
        for _ in range(6):
            plan = s.ask()
            if hasattr(plan, "points"):
                rets = [float(evaluate(run.env, run.policy, p, k, s.hp.env, n=int(plan.rollouts),
                                       T=int(plan.steps))[0])
                        for p, k in zip(plan.points, plan.keys)]
                s.tell({"iteration": int(plan.iteration), "returns": rets})
            else:
                sigma = jnp.broadcast_to(jnp.asarray(s.hp.sigma), plan.theta.shape)
                _, traj = rollouts(run.env, run.policy, plan.theta, sigma, plan.horizons,
                                   plan.keys, s.hp.env,
                                   T_max=int(plan.steps), trajectory=True,
                                   rng_block=s.run.config.resolved().rng_block)
                r = np.asarray(traj.reward)[..., 0].tolist()
                s.tell({"iteration": int(plan.iteration), "rewards": r})
            thetas.append(np.asarray(s.state.theta))
        return digest(*thetas, (folder / "metrics.csv").read_bytes())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"))
    args = ap.parse_args(argv)
    if args.compare:
        a, b = (json.loads(Path(p).read_text()) for p in args.compare)
        moved = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        for k in moved:
            print(f"moved: {k}: {a.get(k)} -> {b.get(k)}")
        print(f"{len(a) - len(moved)} of {len(a)} equal bit for bit" if a else "nothing to compare")
        return 1 if moved else 0
    json.dump(fingerprints(), sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
