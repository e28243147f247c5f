"""Flights: many deterministic full-length episodes in parallel, scored by the environment.

``flights`` runs ``n`` rollouts of ``T`` steps without exploration (the
helicopter: ``T = 6000``, ten minutes of flight) as one vmapped scan and
reports each one's score (the competition return for the helicopter), its
length and whether it ended early (a crash); ``flight_record`` keeps one
flight's every step, for plots.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.core.rollout import Trajectory, evaluate, rollout
from mcem_jax.training import resources


class Flights(NamedTuple):
    score: jax.Array     # (n,) undiscounted score of each flight
    steps: jax.Array     # (n,) steps flown
    crashed: jax.Array   # (n,) ended before T steps

    def summary(self) -> dict:
        score, steps, crashed = map(np.asarray, self)
        return dict(flights=int(score.size), mean=float(score.mean()), sd=float(score.std()),
                    worst=float(score.min()), best=float(score.max()),
                    crashes=int(crashed.sum()),
                    mean_steps_to_crash=float(steps[crashed].mean()) if crashed.any() else None)


def flights(env: Env, policy: Policy, theta, key, env_params, *, n: int, T: int) -> Flights:
    """``n`` deterministic flights of ``T`` steps from ``theta`` (jit it; ``n``, ``T`` static)."""
    _, stats = evaluate(env, policy, jnp.asarray(theta), key, env_params, n=n, T=T)
    return Flights(stats.score, stats.steps, stats.steps < T)


def flight_record(env: Env, policy: Policy, theta, key, env_params, *, T: int) -> Trajectory:
    """One deterministic flight of ``T`` steps with every step recorded (``mask``: before the end)."""
    theta = jnp.asarray(theta, jnp.result_type(float))
    record = jax.jit(lambda th, k: rollout(env, policy, th, jnp.zeros_like(th), jnp.int32(T - 1),
                                           k, env_params, T_max=T, explore=False,
                                           trajectory=True)[1])
    return resources.compile_checked(record, (theta, key), f"recording a flight of {T} steps",
                                     "--steps")(theta, key)
