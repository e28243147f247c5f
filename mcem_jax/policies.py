"""Policies linear in their parameters, with Gaussian parameter-space exploration.

A policy computes ``u_t = g((theta + eps_t)^T phi(x_t))``: parameters
``theta`` (a flat vector), fixed features ``phi`` and a fixed squashing or
clipping ``g``. Exploration ``eps_t ~ N(0, diag(sigma^2))`` is drawn afresh at
every step (the thesis's form) or once per episode (an option); the engine
draws it, the policy only sees ``theta + eps``.

``channel_of_param[j]`` names the reward channel that drives parameter ``j``
(several channels update several parameter blocks from the same rollouts, as
in the helicopter); single-channel policies map every parameter to 0.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class Policy:
    """``apply(theta_eff, obs) -> action``, linear in ``theta_eff``."""

    name: str
    n_params: int
    apply: Callable[[jax.Array, jax.Array], jax.Array]
    channel_of_param: tuple[int, ...]

    @property
    def num_channels(self) -> int:
        return max(self.channel_of_param) + 1


def sigmoid_linear(n_features: int) -> Policy:
    """The synthetic problem's policy: ``u = 1 / (1 + exp(-theta^T x)) - 0.5``, ``|u| < 0.5``."""

    def apply(theta, obs):
        return (jax.nn.sigmoid(jnp.dot(theta, obs)) - 0.5)[None]

    return Policy("sigmoid_linear", n_features, apply, (0,) * n_features)


def linear(n_features: int, n_actions: int = 1, clip: float | None = None) -> Policy:
    """``u = clip(W x)`` with ``W = theta.reshape(n_actions, n_features)``."""

    def apply(theta, obs):
        u = theta.reshape(n_actions, n_features) @ obs
        return u if clip is None else jnp.clip(u, -clip, clip)

    return Policy("linear", n_features * n_actions, apply, (0,) * (n_features * n_actions))
