"""The one schema of ``metrics.csv``, for ``run``, ``sweep`` and sessions (docs/guide.md,
"Output files").

Row ``k`` of a variant and seed describes ``theta_k``:

``variant, seed, iteration``    which run, seed and ``k``; a sweep adds its axes after
                                ``variant``
``rollouts, env_steps``         used to reach ``theta_k``, cumulative (line-search rollouts
                                included; evaluation rollouts are measurement, not counted)
``eval_return``                 the deterministic policy's mean return at ``theta_k``
                                (``nan`` in a session: its robot flies no evaluation)
``explore_return``              the mean return of iteration ``k``'s rollouts (``nan`` on the
                                last row: no update starts there)
``theta_0 .. theta_{d-1}``      ``theta_k``, nine significant digits
``sigma, step_norm``            iteration ``k``'s mean exploration std and
                                ``||theta_{k+1} - theta_k||`` (``nan`` on the last row;
                                ``run`` and sessions)
"""

from __future__ import annotations

import math

import numpy as np

COLUMNS = ("variant", "seed", "iteration", "rollouts", "env_steps", "eval_return",
           "explore_return")
PER_UPDATE = ("sigma", "step_norm")


def header(d: int, axes=(), per_update: bool = True) -> list[str]:
    """The columns for ``d`` parameters (a sweep's ``axes`` after ``variant``)."""
    return ([COLUMNS[0], *axes, *COLUMNS[1:]] + [f"theta_{j}" for j in range(d)]
            + (list(PER_UPDATE) if per_update else []))


def number(v) -> str:
    """A value as ``metrics.csv`` writes it (six significant digits; ``nan`` when missing)."""
    v = float("nan") if v is None else float(v)
    return "nan" if math.isnan(v) else f"{v:.6g}"


def row(variant: str, seed: int, k: int, rollouts: int, env_steps: int, eval_return,
        explore_return, theta, axes_values=(), per_update=None) -> list:
    """One row of :func:`header`'s columns (``per_update``: ``(sigma, step_norm)`` or
    ``None`` for a file without those columns)."""
    out = [variant, *axes_values, int(seed), int(k), int(rollouts), int(env_steps),
           number(eval_return), number(explore_return)]
    out += [f"{float(v):.9g}" for v in np.ravel(theta)]
    if per_update is not None:
        out += [number(v) for v in per_update]
    return out


def result_rows(variant: str, seed0: int, res: dict, axes_values=(), per_update: bool = True):
    """Every row of one result of :func:`mcem_jax.training.loop.train` (arrays ``(seeds, N + 1)``)."""
    S, N1 = res["eval_return"].shape
    for s in range(S):
        for k in range(N1):
            extra = None
            if per_update:
                extra = [res[name][s, k] if name in res and k < N1 - 1 else None
                         for name in PER_UPDATE]
            yield row(variant, seed0 + s, k, res["rollouts"][s, k], res["env_steps"][s, k],
                      res["eval_return"][s, k], res["explore_return"][s, k], res["theta"][s, k],
                      axes_values, extra)
