"""A results file, read and checked against the plan it answers (:mod:`.session`): the
rollouts' rewards (with ``failed`` and ``obs``) or a line search's mean returns. Every way a
file can be wrong is one :class:`SessionError` line naming the key, and a file that passes
gives the update only finite numbers it can use.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mcem_jax.core.base import Results, reads_probabilities
from mcem_jax.experiments.config import ConfigError


class SessionError(ConfigError):
    """A session file or a results file that cannot be used; the session is unchanged."""


def line_returns(line, results: dict):
    """A line search's results: ``iteration`` and ``returns`` (one mean return per point)."""
    n = int(line.points.shape[0])
    _known_keys(results, ("iteration", "returns"), "a line search's")
    _check_iteration(results, int(line.iteration), "the pending line search")
    if "returns" not in results:
        raise SessionError(f"results.returns is missing: {n} numbers, the mean return of "
                           "each line-search point")
    r = real_numbers("results.returns", results["returns"])
    if r.shape != (n,):
        raise SessionError(f"results.returns must be {n} numbers, the mean return of each "
                           f"line-search point, got shape {r.shape}")
    _check_finite("results.returns", r)
    return jnp.asarray(r, jnp.result_type(float))


def rollout_results(plan, run, results: dict) -> Results:
    """``results`` (a results file's content) as :class:`Results`, or one clear error."""
    m, T = plan.eps.shape[0], int(plan.steps)
    K = run.env.num_rewards
    _known_keys(results, ("iteration", "rewards", "failed", "obs"), "a rollouts'")
    _check_iteration(results, int(plan.iteration), "the pending plan")
    rewards = results.get("rewards")
    if rewards is None:
        raise SessionError("results.rewards is missing")
    if isinstance(rewards, np.ndarray):
        real_numbers("results.rewards", rewards)          # its dtype
        rows = list(rewards.reshape(rewards.shape[0], rewards.shape[1], -1)) \
            if rewards.ndim >= 2 else None
    else:
        rows = list(rewards) if isinstance(rewards, (list, tuple)) else None
    if rows is None or len(rows) != m:
        raise SessionError(f"results.rewards must hold {m} rollouts (one list of step "
                           "rewards each)")
    out = np.zeros((m, T, K))
    mask = np.zeros((m, T), bool)
    failed = np.zeros(m, bool)
    if results.get("failed") is not None:
        f = results["failed"]
        ok = (isinstance(f, np.ndarray) and f.dtype.kind == "b") or (
            isinstance(f, list) and all(isinstance(v, bool) for v in f))
        f = np.asarray(f)
        if not ok or f.shape != (m,):
            raise SessionError(f"results.failed must be {m} booleans (true/false)")
        failed = f.astype(bool)
    total = 0.0
    for i, row in enumerate(rows):
        r = real_numbers(f"results.rewards[{i}]", row)
        if r.ndim == 1 and K == 1:
            r = r[:, None]
        if r.ndim != 2 or r.shape[1] != K or r.shape[0] > T:
            raise SessionError(f"results.rewards[{i}] must be at most {T} steps of {K} "
                               f"reward(s) each, got shape {r.shape}")
        n = r.shape[0]
        if failed[i]:
            continue
        used = min(n, int(plan.horizons[i]) + 1)     # steps past the horizon are ignored
        bad = ~np.isfinite(r[:used])
        if bad.any():
            raise SessionError(f"results.rewards[{i}] has a NaN or inf at step "
                               f"{int(np.argwhere(bad)[0][0])}: mark the rollout failed")
        _check_finite(f"results.rewards[{i}]", r[:used])
        total += float(np.sum(np.abs(r[:used])))
        if total >= MAX_TOTAL:
            raise SessionError(f"results.rewards: the rewards' total |r| reaches {total:.3g} "
                               f"by rollout {i}, past {MAX_TOTAL:.3g} (the square root of "
                               "float32's largest number), where the update's sums and "
                               "products overflow: scale the rewards down")
        if reads_probabilities(run.method, run.config) and (r[:used] < 0).any():
            raise SessionError(f"results.rewards[{i}] has a negative reward at step "
                               f"{int(np.argwhere(r[:used] < 0)[0][0])}: EM needs rewards "
                               ">= 0 (set algo.kl_bound to weigh rewards of any sign, "
                               "or transform them, e.g. exp(-cost))")
        out[i, :n], mask[i, :n] = r, True
    dtype = jnp.result_type(float)
    obs = None if plan.norm is None else jnp.asarray(_observations(plan, run, results, mask,
                                                                        failed), dtype)
    return Results(jnp.asarray(out, dtype), jnp.asarray(mask), jnp.asarray(failed), obs)


def _observations(plan, run, results: dict, mask, failed) -> np.ndarray:
    """``results.obs`` (a normalising session's: per rollout the raw observation of each
    step its reward was for) as ``(m, T, n)``, or one clear error."""
    m, T = mask.shape
    n = run.env.obs_size
    got = results.get("obs")
    if got is None:
        raise SessionError("results.obs is missing: this session normalises observations "
                           "(algo.normalize_obs), so each rollout reports the observation "
                           "of every step it has a reward for")
    rows = list(got) if isinstance(got, (list, tuple, np.ndarray)) else None
    if rows is None or len(rows) != m:
        raise SessionError(f"results.obs must hold {m} rollouts (a list of step "
                           "observations each)")
    out = np.zeros((m, T, n))
    for i, row in enumerate(rows):
        if failed[i]:
            continue
        o = real_numbers(f"results.obs[{i}]", row)
        steps = int(mask[i].sum())
        if o.shape != (steps, n):
            raise SessionError(f"results.obs[{i}] must be {steps} steps (as its rewards) of "
                               f"{n} numbers each, got shape {o.shape}")
        if not np.all(np.isfinite(o)):
            raise SessionError(f"results.obs[{i}] has a NaN or inf: mark the rollout failed")
        out[i, :steps] = o
    return out


# the most the rewards of one iteration may add up to (in |r|): the update forms products of
# such sums (reward-weighted exploration and its square), which must stay finite in float32
MAX_TOTAL = float(np.sqrt(np.finfo(np.float32).max))


def real_numbers(path: str, value) -> np.ndarray:
    """``value`` (a results file's list or array) as float64, or one :class:`SessionError`:
    booleans, strings, complex numbers and nulls are not rewards."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise SessionError(f"{path} must hold real numbers, got an array of dtype "
                               f"{value.dtype}")
        return value.astype(np.float64)

    def walk(v):
        if isinstance(v, (list, tuple)):
            for x in v:
                walk(x)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SessionError(f"{path} must hold numbers, got {v!r} ({type(v).__name__})")
    walk(value)
    try:
        return np.asarray(value, np.float64)
    except (TypeError, ValueError, OverflowError):
        raise SessionError(f"{path} is not a list of numbers of one shape") from None


def _check_finite(path: str, r: np.ndarray) -> None:
    """Finite after the cast to the engine's float32 (1e39 would become inf)."""
    with np.errstate(over="ignore"):
        cast = r.astype(np.float32)
    bad = ~np.isfinite(cast)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise SessionError(f"{path}{list(where)} = {r[where]!r} is not a finite float32 (at "
                           f"most {float(np.finfo(np.float32).max):.3g})")


def _known_keys(results: dict, known: tuple, what: str) -> None:
    """Refuse keys a results file has no use for (a misspelt ``failed`` would otherwise be
    ignored, and the rollouts it marks learned from), naming them."""
    unknown = sorted(set(results) - set(known))
    if unknown:
        shown = ", ".join(repr(k[:40]) for k in unknown[:5]) + (", ..." if len(unknown) > 5 else "")
        raise SessionError(f"results has unknown key(s) {shown}: {what} results file holds "
                           f"{', '.join(known)}")


def _check_iteration(results: dict, want: int, what: str) -> None:
    it = results.get("iteration")
    if isinstance(it, np.ndarray) and it.shape == () and it.dtype.kind in "iu":
        it = int(it)
    if isinstance(it, bool) or not isinstance(it, int):
        raise SessionError(f"results.iteration must be an integer ({what} is iteration {want}), "
                           f"got {it!r}")
    if it != want:
        raise SessionError(f"results.iteration = {it}: {what} is iteration {want} (results "
                           "must answer the last ask)")


def read_results(path) -> dict:
    """A results file (``.json`` or ``.npz``) as a dict (its top level an object)."""
    path = Path(path)
    if not path.is_file():
        raise SessionError(f"results file {path} not found")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        data = json.loads(path.read_text(encoding="utf-8"))
    except Exception as e:
        raise SessionError(f"{path}: not a results file ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise SessionError(f"{path}: a results file is a JSON object with iteration and rewards "
                           f"(or returns), got a {type(data).__name__}")
    return data
