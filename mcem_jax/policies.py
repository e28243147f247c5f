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
from typing import Any, Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class Policy:
    """``apply(theta_eff, obs) -> action``, linear in ``theta_eff``.

    ``spec`` describes the policy for a program without JAX: its family and options as
    ``(key, value)`` pairs (``(("family", "linear"), ("n_features", 4), ...)``), which
    ``mcem-jax export`` writes and ``mcem_jax/numpy_controller.py`` rebuilds in NumPy;
    ``None`` for a policy of one's own that has no NumPy form."""

    name: str
    n_params: int
    apply: Callable[[jax.Array, jax.Array], jax.Array]
    channel_of_param: tuple[int, ...]
    default_theta: tuple[float, ...] | None = None   # the start a config gets by default (None: 0)
    spec: tuple[tuple[str, Any], ...] | None = None

    def describe(self) -> dict | None:
        """``spec`` as a dict (``None`` without one)."""
        return None if self.spec is None else dict(self.spec)

    @property
    def num_channels(self) -> int:
        return max(self.channel_of_param) + 1


def sigmoid_linear(n_features: int) -> Policy:
    """The synthetic problem's policy: ``u = 1 / (1 + exp(-theta^T x)) - 0.5``, ``|u| < 0.5``."""

    def apply(theta, obs):
        return (jax.nn.sigmoid(jnp.dot(theta, obs)) - 0.5)[None]

    return Policy("sigmoid_linear", n_features, apply, (0,) * n_features,
                  spec=(("family", "sigmoid_linear"), ("n_features", n_features)))


def linear(n_features: int, n_actions: int = 1, clip: float | None = None) -> Policy:
    """``u = clip(W x)`` with ``W = theta.reshape(n_actions, n_features)``."""

    def apply(theta, obs):
        u = theta.reshape(n_actions, n_features) @ obs
        return u if clip is None else jnp.clip(u, -clip, clip)

    return Policy("linear", n_features * n_actions, apply, (0,) * (n_features * n_actions),
                  spec=(("family", "linear"), ("n_features", n_features),
                        ("n_actions", n_actions), ("clip", None if clip is None else float(clip))))


# The helicopter controller (thesis eqs 3.5-3.8, §3.2): four linear sub-controllers, 12
# weights in the order below. The competition's weak baseline has this form and these weights.
HELICOPTER_WEIGHTS = ("y", "roll", "v", "x", "pitch", "u", "yaw", "z", "w",
                      "trim_a", "trim_e", "trim_c")
HELICOPTER_BASELINE = (0.0196, 0.7475, 0.0367, 0.0185, 0.7904, 0.0322, 0.1969, 0.0513, 0.1348,
                       0.02, 0.0, 0.23)
# Reward channels of the thesis, and the channel of each weight above.
HELICOPTER_CHANNELS = ("longitudinal", "lateral", "main", "tail")
_HELI_CHANNEL_OF = (1, 1, 1, 0, 0, 0, 3, 2, 2, 1, 0, 2)


def helicopter_blocks(channels: bool = True) -> Policy:
    """The four sub-controllers, from the 12 observations (body velocity ``u, v, w``,
    body position error ``x, y, z``, rates, quaternion ``qx, qy, qz``):

    * lateral (aileron):        ``a0 = -w_y y - w_v v - w_roll qx + trim_a``
    * longitudinal (elevator):  ``a1 = -w_x x - w_u u + w_pitch qy + trim_e``
    * tail rotor (rudder):      ``a2 = -w_yaw qz``
    * main rotor (collective):  ``a3 = w_z z + w_w w + trim_c``

    With ``channels`` each block's weights are driven by its own reward channel
    (``HELICOPTER_CHANNELS``), else all by one. The simulator clips the actions
    to ``[-1, 1]``. The default start is the weak baseline.
    """

    def apply(theta, obs):
        wy, wroll, wv, wx, wpitch, wu, wyaw, wz, ww, ta, te, tc = (theta[i] for i in range(12))
        u, v, w, x, y, z = (obs[i] for i in range(6))
        qx, qy, qz = obs[9], obs[10], obs[11]
        return jnp.stack([-wy * y - wv * v - wroll * qx + ta,
                          -wx * x - wu * u + wpitch * qy + te,
                          -wyaw * qz,
                          wz * z + ww * w + tc])

    return Policy("helicopter_blocks", 12, apply, _HELI_CHANNEL_OF if channels else (0,) * 12,
                  HELICOPTER_BASELINE, spec=(("family", "helicopter_blocks"),))
