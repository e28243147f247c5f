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
    ``mcem-jax export`` writes and ``mcem_jax/experiments/numpy_controller.py`` rebuilds in NumPy;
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


# --- beyond linear: a neural network and radial features ---------------------------------------

ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu, "elu": jax.nn.elu}
SQUASHES = ("none", "tanh", "clip")


def mlp_shapes(n_features: int, n_actions: int, hidden: tuple[int, ...]):
    """The layers' ``(out, in)`` shapes, input to output."""
    sizes = (n_features, *hidden, n_actions)
    return tuple((sizes[i + 1], sizes[i]) for i in range(len(sizes) - 1))


def mlp(n_features: int, n_actions: int = 1, hidden: tuple[int, ...] = (16,),
        activation: str = "tanh", squash: str = "none", bound: float = 1.0,
        init_scale: float = 1.0, seed: int = 0) -> Policy:
    """A multilayer perceptron, ``u = g(W_L h_{L-1} + b_L)``, ``h_l = act(W_l h_{l-1} + b_l)``,
    ``h_0 = x``; ``g`` is ``bound tanh(.)``, ``clip(., -bound, bound)`` or nothing. ``theta``
    is one flat vector, each layer's ``W_l`` (row-major, ``(out, in)``) then ``b_l``, so every
    method explores and updates it as it does a linear policy's. The default start: hidden
    weights ``N(0, init_scale^2 / in)`` from ``seed``, biases 0, the output layer 0 (the
    policy starts at ``u = g(0)``)."""
    import numpy as np

    shapes = mlp_shapes(n_features, n_actions, tuple(hidden))
    act = ACTIVATIONS[activation]
    sizes = [o * i + o for o, i in shapes]
    n = sum(sizes)

    def apply(theta, obs):
        h, k = obs, 0
        for j, (o, i) in enumerate(shapes):
            W = theta[k:k + o * i].reshape(o, i)
            b = theta[k + o * i:k + o * i + o]
            k += o * i + o
            h = W @ h + b
            if j < len(shapes) - 1:
                h = act(h)
        if squash == "tanh":
            return bound * jnp.tanh(h)
        return jnp.clip(h, -bound, bound) if squash == "clip" else h

    rng = np.random.default_rng(seed)
    start = []
    for j, (o, i) in enumerate(shapes):
        last = j == len(shapes) - 1
        start += ([0.0] * (o * i) if last else
                  (rng.standard_normal(o * i) * init_scale / np.sqrt(i)).tolist())
        start += [0.0] * o
    spec = (("family", "mlp"), ("n_features", n_features), ("n_actions", n_actions),
            ("hidden", tuple(int(h) for h in hidden)), ("activation", activation),
            ("squash", squash), ("bound", float(bound)))
    return Policy("mlp", n, apply, (0,) * n, tuple(float(v) for v in start), spec=spec)


def rbf_centres(low, high, n: int, kind: str = "grid", seed: int = 0):
    """Centres over the box ``[low, high]`` (per feature): a grid of ``n`` per feature
    (``n^d`` centres) or ``n`` drawn uniformly with ``seed``. ``(C, d)`` NumPy array."""
    import numpy as np

    low, high = np.asarray(low, float), np.asarray(high, float)
    if kind == "grid":
        axes = [np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2])
                for lo, hi in zip(low, high)]
        return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    return np.random.default_rng(seed).uniform(low, high, (n, low.size))


def rbf(n_features: int, n_actions: int, centres, widths, normalize: bool = False,
        bias: bool = True) -> Policy:
    """Radial features, ``u = W phi(x)``: ``phi_c(x) = exp(-sum_i ((x_i - c_i) / w_i)^2 / 2)``
    for each centre ``c`` (``normalize``: divided by their sum), and a constant 1 with
    ``bias``. ``W = theta.reshape(n_actions, C (+ 1))``."""
    import numpy as np

    C = np.asarray(centres, float).reshape(-1, n_features)
    w = np.broadcast_to(np.asarray(widths, float), (n_features,))
    n_phi = C.shape[0] + int(bias)
    Cj, wj = jnp.asarray(C), jnp.asarray(w)

    def apply(theta, obs):
        z = (obs[None, :] - Cj.astype(obs.dtype)) / wj.astype(obs.dtype)
        phi = jnp.exp(-0.5 * jnp.sum(z * z, axis=1))
        if normalize:
            phi = phi / (jnp.sum(phi) + 1e-12)
        if bias:
            phi = jnp.concatenate([phi, jnp.ones((1,), phi.dtype)])
        return theta.reshape(n_actions, n_phi) @ phi

    spec = (("family", "rbf"), ("n_features", n_features), ("n_actions", n_actions),
            ("centres", tuple(tuple(float(v) for v in c) for c in C)),
            ("widths", tuple(float(v) for v in w)), ("normalize", bool(normalize)),
            ("bias", bool(bias)))
    return Policy("rbf", n_actions * n_phi, apply, (0,) * (n_actions * n_phi), spec=spec)
