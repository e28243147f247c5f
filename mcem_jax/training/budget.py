"""A budget of environment steps (``train.env_steps``): each (run, seed) member trains until it
has used the budget, then holds its parameters while the others go on; training ends when
every member has spent it (or at ``train.iterations``).

A member spends the budget with the update that takes its environment steps (evaluation not
counted) to at least the budget. From the next iteration ``c`` on it is *held*: every row
``k >= c`` is its row ``c`` (``theta_c``, the return of ``theta_c``'s evaluation at iteration
``c``, no rollouts, no steps, no update: ``step_norm`` 0, the update's other floats NaN), and
its final parameters and return are ``theta_c``'s. The rows are the training loops' (one dict
of ``(seeds, ...)`` arrays per run and iteration, :mod:`mcem_jax.training.loop`); these helpers only
read and write them on the host, so the compiled programs are the same with and without a
budget.
"""

from __future__ import annotations

import numpy as np

# the row keys that describe theta_k rather than the update from it
KEPT = ("eval_return", "theta")


def used(rows, p: int, seeds: int) -> np.ndarray:
    """Run ``p``'s environment steps so far, per seed ``(S,)``."""
    if not rows:
        return np.zeros((seeds,), np.int64)
    return np.sum([np.asarray(r[p]["env_steps"], np.int64) for r in rows], 0)


def spent(budget: int, rows, P: int, seeds: int) -> list[np.ndarray]:
    """Per run, which seeds have spent ``budget`` (all ``False`` with no budget)."""
    return [used(rows, p, seeds) >= budget if budget > 0 else np.zeros((seeds,), bool)
            for p in range(P)]


def all_spent(budget: int, rows, P: int, seeds: int) -> bool:
    """Whether every member has spent ``budget`` (never with no budget): training ends."""
    return budget > 0 and all(m.all() for m in spent(budget, rows, P, seeds))


def dispatch(budget: int, most: int | None, rows, P: int, seeds: int, k: int) -> int:
    """``k`` iterations a dispatch, fewer near the budget: at most ``ceil(left / most)`` for
    the member with the least budget ``left`` that has not spent it (``most``: the method's
    most steps an update, ``Method.steps``), so that no member updates past the iteration at
    which it spends the budget, whatever the dispatch sizes (one a dispatch for a method that
    declares no bound)."""
    if budget <= 0:
        return k
    if not most:
        return 1
    left = [budget - u for p in range(P) for u in used(rows, p, seeds) if u < budget]
    return max(1, min([k] + [-(-x // most) for x in left]))


def held(row: dict) -> dict:
    """A member's row as held: :data:`KEPT` as they are, no rollouts or steps, ``step_norm``
    0, the update's other floats NaN (its integers and flags 0)."""
    out = {}
    for key, v in row.items():
        v = np.asarray(v)
        if key in KEPT:
            out[key] = v.copy()
        elif np.issubdtype(v.dtype, np.floating) and key != "step_norm":
            out[key] = np.full_like(v, np.nan)
        else:
            out[key] = np.zeros_like(v)
    return out


def member(row: dict, s: int) -> dict:
    """Seed ``s``'s values of a run's row."""
    return {key: np.asarray(v)[s] for key, v in row.items()}


def held_row(rows, p: int, s: int, budget: int) -> dict | None:
    """Run ``p``'s seed ``s``'s held row, once it has one (the row of the iteration after the
    update that spent the budget), else ``None``."""
    steps = np.asarray([r[p]["env_steps"][s] for r in rows], np.int64)
    at = np.flatnonzero(np.concatenate([[0], np.cumsum(steps)]) >= budget)
    return member(rows[at[0]][p], s) if at.size and at[0] < len(rows) else None


def held_return(rows, p: int, s: int, budget: int) -> float | None:
    """A member's final return when it holds (its held row's: its final theta is its
    ``theta_c``), else ``None`` (no budget, or no held row yet: evaluate its final theta)."""
    got = held_row(rows, p, s, budget) if budget > 0 else None
    return None if got is None else float(got["eval_return"])


def hold(chunk: list[list[dict]], rows, spent_before: list[np.ndarray], budget: int) -> None:
    """A dispatch's rows ``chunk`` (per iteration, per run) with every member that had spent
    the budget before it held (in place): its held row, formed from the dispatch's first
    row when it has none yet."""
    for p, mask in enumerate(spent_before):
        if not mask.any():
            continue
        for per in chunk:                    # writable copies of the fetched arrays
            per[p] = {key: np.array(v) for key, v in per[p].items()}
        for s in np.flatnonzero(mask):
            got = held_row(rows, p, int(s), budget) or held(member(chunk[0][p], int(s)))
            for per in chunk:
                for key, v in got.items():
                    per[p][key][s] = v
