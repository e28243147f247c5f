"""Observation normalisation (ARS V2: Mania, Guy & Recht 2018, Algorithm 2, line 5).

The policy sees ``z = diag(Sigma)^{-1/2} (x - mu)`` instead of the observation ``x``, with
``mu`` and ``Sigma`` the running mean and variance of every observation of the rollouts told
so far (all iterations, every counted step). The statistics are fixed during an iteration
and updated from its rollouts after it (the paper's line 8). Before any data ``mu = 0`` and
``Sigma = I``; an entry whose standard deviation is below ``MIN_STD`` (a constant
observation) is fed as 0, as the ARS code does.

Three pieces, used by any method (``[algo] normalize_obs = true``; :mod:`mcem_jax.training.driver`
wraps the method):

- :class:`ObsNorm` holds the statistics (count, mean, sum of squared deviations) in the
  training state, so they are saved, restored and resumed with it;
- :class:`Normalized` is what the rollouts fly with: the environment's params and the
  normaliser's ``(shift, scale)``, so every flight inside JAX (the update's, the
  evaluation's, a test set's) applies the same ``z = (x - shift) * scale``;
- :func:`moments_reducer` folds a rollout's observations into shifted sums, the same
  function for rollouts flown by the compiled loop and for recorded ones
  (:func:`mcem_jax.core.statistics.reduce_steps` with ``Results.obs``), merged into the running
  statistics by Chan et al.'s parallel update.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.base import Reducer, Step

MIN_STD = 1e-7       # an observation entry with a smaller std is fed to the policy as 0


class ObsNorm(NamedTuple):
    """Running statistics of the observations seen: ``count`` steps, their ``mean`` and
    ``m2 = sum (x - mean)^2`` per entry."""

    count: jax.Array     # ()   float
    mean: jax.Array      # (n,)
    m2: jax.Array        # (n,)

    @classmethod
    def empty(cls, n: int, dtype=jnp.float32) -> "ObsNorm":
        return cls(jnp.zeros((), dtype), jnp.zeros((n,), dtype), jnp.zeros((n,), dtype))

    def std(self):
        """The sample standard deviation per entry (1 with fewer than two steps seen)."""
        var = self.m2 / jnp.maximum(self.count - 1, 1)
        return jnp.where(self.count >= 2, jnp.sqrt(var), 1.0)

    def shift_scale(self):
        """``(mu, 1 / sqrt(Sigma))``, a scale of 0 where the std is below ``MIN_STD``."""
        std = self.std()
        ok = std >= MIN_STD
        return self.mean, jnp.where(ok, 1.0 / jnp.where(ok, std, 1.0), 0.0)

    def merge(self, moments: "Moments") -> "ObsNorm":
        """The statistics with a batch's added (Chan, Golub & LeVeque 1979): the batch's
        ``n``, ``mean_b = c + S1 / n`` and ``m2_b = S2 - S1^2 / n`` from its sums shifted by
        ``c``, then ``delta = mean_b - mean``, ``mean += delta n / N``,
        ``m2 += m2_b + delta^2 count n / N`` with ``N = count + n``."""
        n = moments.count
        safe = jnp.maximum(n, 1)
        mean_b = moments.shift + moments.s1 / safe
        m2_b = jnp.maximum(moments.s2 - moments.s1 ** 2 / safe, 0.0)
        total = self.count + n
        delta = mean_b - self.mean
        w = jnp.where(total > 0, n / jnp.maximum(total, 1), 0.0)
        got = ObsNorm(total, self.mean + delta * w,
                      self.m2 + m2_b + delta ** 2 * self.count * w)
        return jax.tree.map(lambda new, old: jnp.where(n > 0, new, old), got, self)


class Moments(NamedTuple):
    """A batch's observations as sums shifted by ``shift`` (the normaliser's mean when they
    were flown: small numbers, little cancellation): ``s1 = sum (x - c)``,
    ``s2 = sum (x - c)^2`` over ``count`` steps."""

    count: jax.Array
    s1: jax.Array
    s2: jax.Array
    shift: jax.Array


def moments_reducer(shift) -> Reducer:
    """A rollout's counted observations as :class:`Moments` (the observation each action was
    taken from). A rollout whose observations or rewards are not all finite gives none:
    ``finite`` rides along and :func:`batch_moments` drops it."""
    shift = jnp.asarray(shift)
    dtype = shift.dtype

    def init():
        z = jnp.zeros(shift.shape, dtype)
        return Moments(jnp.zeros((), dtype), z, z, shift), jnp.ones((), bool)

    def step(carry, s: Step):
        mom, finite = carry
        x = jnp.asarray(s.obs, dtype) - shift
        ok = jnp.all(jnp.isfinite(x))
        finite = finite & jnp.where(s.mask, ok & jnp.all(jnp.isfinite(s.reward))
                                    & s.obs_finite, True)
        x = jnp.where(s.mask & ok, x, 0.0)
        return Moments(mom.count + s.mask.astype(dtype), mom.s1 + x, mom.s2 + x * x,
                       shift), finite

    return Reducer(init, step)


def batch_moments(per_rollout) -> Moments:
    """The rollouts' :class:`Moments` (stacked, with their ``finite`` flags) summed over the
    finite rollouts."""
    mom, finite = per_rollout
    keep = lambda x: jnp.sum(jnp.where(finite.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0), 0)
    return Moments(keep(mom.count), keep(mom.s1), keep(mom.s2), mom.shift[0])


class Normalized(NamedTuple):
    """The params rollouts fly with under a normaliser: the environment's own (``env``) and
    ``z = (x - shift) * scale`` applied to every observation before the policy."""

    env: Any
    shift: jax.Array
    scale: jax.Array

    def apply(self, obs):
        return (obs - self.shift) * self.scale


def split(params):
    """``(normaliser or None, the environment's params)``."""
    if isinstance(params, Normalized):
        return params, params.env
    return None, params


class NormState(NamedTuple):
    """A method's state with the observation statistics beside it (``inner``: the method's
    own). ``theta`` and ``iteration`` read through, so the training loop sees a state."""

    inner: Any
    obs: ObsNorm

    @property
    def theta(self):
        return self.inner.theta

    @property
    def iteration(self):
        return self.inner.iteration


def flown_params(state, params):
    """The params a controller of ``state`` flies with: ``params`` themselves, or under a
    normaliser (:class:`NormState`) the :class:`Normalized` of its statistics."""
    if isinstance(state, NormState):
        return Normalized(params, *state.obs.shift_scale())
    return params


def stacked_norm(states):
    """``(shift (M, n), scale (M, n))`` of states stacked over ``M`` members (seeds), or
    ``None`` when they are not :class:`NormState`."""
    if not isinstance(states, NormState):
        return None
    return jax.vmap(ObsNorm.shift_scale)(states.obs)


def norm_of(state):
    """``(shift, scale)`` of a :class:`NormState`, ``None`` for any other state."""
    return state.obs.shift_scale() if isinstance(state, NormState) else None


def numpy_normalizer(shift, scale):
    """``x -> (x - shift) * scale`` in NumPy (float64), for a controller exported from a run
    trained with ``normalize_obs``."""
    shift, scale = np.asarray(shift, np.float64), np.asarray(scale, np.float64)
    return lambda obs: (np.asarray(obs, np.float64) - shift) * scale


# ---------------------------------------------------------------------------------------------
# The run folder's normaliser.json: each variant's and seed's final (shift, scale)

FILE = "normalizer.json"


def normalizes(run) -> bool:
    """Whether ``run``'s config turns the normaliser on (``algo.normalize_obs``, as its
    resolved table records it)."""
    return bool(run.resolved.get("algo", {}).get("normalize_obs"))


def table(results) -> dict | None:
    """``{variant: {seed: {"shift": [...], "scale": [...]}}}`` of ``[(run, result)]`` for the
    variants trained with ``normalize_obs`` (``None`` when none was)."""
    out = {}
    for run, res in results:
        if "obs_shift" in res:
            out[run.name] = {str(run.seed + s): {"shift": np.asarray(sh).tolist(),
                                                 "scale": np.asarray(sc).tolist()}
                             for s, (sh, sc) in enumerate(zip(res["obs_shift"],
                                                              res["obs_scale"]))}
    return out or None


def read_table(path, variant: str, n: int) -> dict | None:
    """``{seed: (shift, scale)}`` of ``variant`` in a run's ``normalizer.json`` (``None``:
    no file, or the variant was not normalised); ``ValueError`` for a file that is not one
    or a vector not of ``n`` entries."""
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        got = data.get(variant)
        if got is None:
            return None
        out = {int(seed): (np.asarray(v["shift"], np.float64), np.asarray(v["scale"], np.float64))
               for seed, v in got.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: not a normalizer.json written by `mcem-jax run` "
                         f"({type(e).__name__}: {e})") from None
    for seed, (shift, scale) in out.items():
        if shift.shape != (n,) or scale.shape != (n,):
            raise ValueError(f"{path}: variant '{variant}' seed {seed}: shift and scale must "
                             f"have {n} entries (the observation's size)")
    return out
