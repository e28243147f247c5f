"""A robot's own program driving the learner through files, as a real robot would.

    python scripts/robot_example.py [--session runs/robot-session] [--iterations 20]

The "robot" is the 2-D synthetic problem (thesis §3.1) simulated in plain NumPy, or with
``--robot cartpole`` gymnasium's CartPole-v1 (``configs/cartpole.toml``), each with no JAX in its
loop: the program applies the linear policy itself. A real robot's program replaces
:func:`fly`. Each iteration it runs
``mcem-jax ask SESSION`` in a separate process, reads ``SESSION/plan.json``, flies every rollout
(``params[i][t]`` at step ``t``, for ``horizons[i] + 1`` steps), writes a results file and runs
``mcem-jax tell SESSION results.json``. Kill it at any point and run it again: the session
goes on where it stopped (a pending plan is handed out again, unchanged).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def fly(plan: dict, rng: np.random.Generator, noise: float = 0.003) -> list[list[float]]:
    """Every rollout of the plan on the NumPy robot: its rewards, step by step (a rollout
    ends after ``horizons[i] + 1`` steps)."""
    rewards = []
    for i, horizon in enumerate(plan["horizons"]):
        params = np.asarray(plan["params"][i])
        x1, x2, out = 1.0 + 0.01 * rng.standard_normal(), 0.0, []
        for t in range(horizon + 1):
            w = params[min(t, len(params) - 1)]                    # per step, or per episode
            u = 1.0 / (1.0 + np.exp(-(w[0] * x1 + w[1] * x2))) - 0.5
            x2 = x2 - u + noise * rng.standard_normal()
            x1 = x1 - 0.1 * x2 + noise * rng.standard_normal()
            out.append(float(np.exp(-0.5 * (x1 * x1 + x2 * x2) / 0.03 ** 2)))
        rewards.append(out)
    return rewards


def fly_cartpole(plan: dict, rng: np.random.Generator, noise: float = 0.0):
    """The plan's rollouts on gymnasium's CartPole-v1: push right when ``params . obs > 0``;
    an episode that ends early reports fewer steps."""
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    rewards = []
    for i, horizon in enumerate(plan["horizons"]):
        params = np.asarray(plan["params"][i])
        obs, _ = env.reset(seed=int(rng.integers(2 ** 31)))
        out = []
        for t in range(horizon + 1):
            w = params[min(t, len(params) - 1)]
            obs, r, terminated, truncated, _ = env.step(int(w @ obs > 0))
            out.append(float(r))
            if terminated or truncated:
                break
        rewards.append(out)
    env.close()
    return rewards


ROBOTS = {"synthetic": (fly, ROOT / "configs" / "synthetic.toml"),
          "cartpole": (fly_cartpole, ROOT / "configs" / "cartpole.toml")}


def evaluate(plan: dict, rng: np.random.Generator, robot=fly) -> list[float]:
    """A line search's points: each flown ``rollouts`` times for ``steps`` steps without
    exploration; their mean returns."""
    returns = []
    for point in plan["points"]:
        one = dict(horizons=[plan["steps"] - 1] * plan["rollouts"],
                   params=[[point]] * plan["rollouts"])
        returns.append(float(np.mean([sum(r) for r in robot(one, rng)])))
    return returns


def mcem_jax(*args: str) -> str:
    done = subprocess.run([sys.executable, "-m", "mcem_jax.cli", *args], capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise SystemExit(done.stderr.strip() or f"mcem-jax {args[0]} failed")
    return done.stdout.strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, default=Path("runs") / "robot-session")
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="the robot's own noise")
    ap.add_argument("--robot", choices=list(ROBOTS), default="synthetic")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config overrides when the session starts, e.g. "
                    "'algo.line_search=\"sequential\"'")
    args = ap.parse_args(argv)
    robot, config = ROBOTS[args.robot]
    start = [] if (args.session / "config.toml").is_file() else (
        ["--config", str(config)] + [a for kv in args.set for a in ("--set", kv)])
    rng = np.random.default_rng(args.seed)
    for _ in range(args.iterations):
        print(mcem_jax("ask", str(args.session), *start), flush=True)
        start = []
        plan = json.loads((args.session / "plan.json").read_text())
        results = dict(iteration=plan["iteration"], rewards=robot(plan, rng))
        path = args.session / "results.json"
        path.write_text(json.dumps(results))
        told = mcem_jax("tell", str(args.session), str(path))
        print(told, flush=True)
        if "line search" in told:               # algo.line_search on: evaluate its points
            print(mcem_jax("ask", str(args.session)), flush=True)
            plan = json.loads((args.session / "plan.json").read_text())
            path.write_text(json.dumps(dict(iteration=plan["iteration"],
                                            returns=evaluate(plan, rng, robot))))
            print(mcem_jax("tell", str(args.session), str(path)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
