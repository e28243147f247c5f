"""A learned controller for a robot's own computer: NumPy only, no JAX, no mcem-jax.

``mcem-jax export RUN`` copies this file beside ``controllers.json`` (and ``controllers.npz``)
as ``mcem_controller.py``. On the robot::

    from mcem_controller import load, available
    available("export")                          # [("mcem", 0), ("mcem", 1), ...]
    ctrl = load("export", variant="mcem", seed=0)   # default: the first variant, first seed
    u = ctrl.act(obs)                            # obs (obs_size,) or a batch (n, obs_size)

``act`` computes the deterministic policy ``u = g(theta^T phi(obs))`` with the learned
``theta``, exactly as the engine's policy family does (its docstring names the family's
equation). For an environment that maps the policy's output to its own actions (gymnasium's
``Discrete`` spaces: a threshold or an argmax; ``Box``: clipped to its bounds), ``act``
returns the environment's action and ``output`` the policy's raw output.

The file format (``controllers.json``, format 1)::

    {"format": 1, "controllers": [{"variant": ..., "label": ..., "seed": ..., "env": ...,
      "obs_size": n, "action_size": a, "policy": {"family": ..., options...},
      "action": {"kind": "identity" | "threshold" | "argmax" | "box", "low", "high"},
      "theta": [...], "obs_shift": [...], "obs_scale": [...]}, ...]}

``obs_shift`` and ``obs_scale`` (optional) are an observation normaliser: the policy is fed
``(obs - obs_shift) * obs_scale`` (a run trained with ``normalize_obs``, ARS V2's states).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FORMAT = 1
FILE = "controllers.json"


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))          # 1 / (1 + exp(-x)), without overflow


def _linear(spec, theta, obs):
    """``u = clip(W obs)``, ``W = theta.reshape(n_actions, n_features)``."""
    W = theta.reshape(int(spec["n_actions"]), int(spec["n_features"]))
    u = obs @ W.T
    clip = spec.get("clip")
    return u if clip is None else np.clip(u, -clip, clip)


def _sigmoid_linear(spec, theta, obs):
    """``u = 1 / (1 + exp(-theta^T obs)) - 0.5`` (one action)."""
    return (_sigmoid(obs @ theta) - 0.5)[..., None]


def _helicopter_blocks(spec, theta, obs):
    """The helicopter's four sub-controllers (thesis eqs 3.5-3.8), 12 weights."""
    wy, wroll, wv, wx, wpitch, wu, wyaw, wz, ww, ta, te, tc = theta
    u, v, w, x, y, z = (obs[..., i] for i in range(6))
    qx, qy, qz = obs[..., 9], obs[..., 10], obs[..., 11]
    return np.stack([-wy * y - wv * v - wroll * qx + ta,
                     -wx * x - wu * u + wpitch * qy + te,
                     -wyaw * qz,
                     wz * z + ww * w + tc], axis=-1)


_ACT = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0),
        "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))}


def _mlp(spec, theta, obs):
    """``h_l = act(W_l h_{l-1} + b_l)``, ``u = g(W_L h + b_L)``; ``theta`` is each layer's
    ``W_l`` (row-major, ``(out, in)``) then ``b_l``."""
    sizes = [int(spec["n_features"]), *map(int, spec["hidden"]), int(spec["n_actions"])]
    h, k = obs, 0
    for j in range(len(sizes) - 1):
        o, i = sizes[j + 1], sizes[j]
        W, b = theta[k:k + o * i].reshape(o, i), theta[k + o * i:k + o * i + o]
        k += o * i + o
        h = h @ W.T + b
        if j < len(sizes) - 2:
            h = _ACT[spec["activation"]](h)
    bound = float(spec["bound"])
    if spec["squash"] == "tanh":
        return bound * np.tanh(h)
    return np.clip(h, -bound, bound) if spec["squash"] == "clip" else h


def _rbf(spec, theta, obs):
    """``u = W phi(obs)``, ``phi_c = exp(-sum_i ((obs_i - c_i) / w_i)^2 / 2)`` (normalised:
    over their sum), a constant 1 last with ``bias``."""
    C, w = np.asarray(spec["centres"], float), np.asarray(spec["widths"], float)
    z = (obs[..., None, :] - C) / w
    phi = np.exp(-0.5 * np.sum(z * z, axis=-1))
    if spec["normalize"]:
        phi = phi / (phi.sum(axis=-1, keepdims=True) + 1e-12)
    if spec["bias"]:
        phi = np.concatenate([phi, np.ones(phi.shape[:-1] + (1,))], axis=-1)
    return phi @ theta.reshape(int(spec["n_actions"]), phi.shape[-1]).T


FAMILIES = {"linear": _linear, "sigmoid_linear": _sigmoid_linear,
            "helicopter_blocks": _helicopter_blocks, "mlp": _mlp, "rbf": _rbf}


class Controller:
    """One variant's and seed's learned parameters with its policy."""

    def __init__(self, entry: dict):
        self.variant, self.label, self.seed = entry["variant"], entry["label"], entry["seed"]
        self.env, self.policy, self.action = entry["env"], entry["policy"], entry["action"]
        self.obs_size, self.action_size = int(entry["obs_size"]), int(entry["action_size"])
        self.theta = np.asarray(entry["theta"], np.float64)
        self.obs_shift = np.asarray(entry.get("obs_shift", 0.0), np.float64)
        self.obs_scale = np.asarray(entry.get("obs_scale", 1.0), np.float64)
        family = self.policy.get("family")
        if family not in FAMILIES:
            raise ValueError(f"policy family {family!r} has no NumPy form here; known: "
                             f"{sorted(FAMILIES)}")
        self._output = FAMILIES[family]

    def output(self, obs) -> np.ndarray:
        """The policy's output for ``obs`` (``(obs_size,)`` or ``(n, obs_size)``)."""
        obs = np.asarray(obs, np.float64)
        if obs.shape[-1:] != (self.obs_size,) or obs.ndim > 2:
            raise ValueError(f"obs must have shape ({self.obs_size},) or (n, {self.obs_size}), "
                             f"got {obs.shape}")
        return self._output(self.policy, self.theta, (obs - self.obs_shift) * self.obs_scale)

    def act(self, obs):
        """The action the environment takes for ``obs`` (see the module docstring)."""
        u = self.output(obs)
        kind = self.action.get("kind", "identity")
        if kind == "threshold":
            return (u[..., 0] > 0).astype(np.int64)
        if kind == "argmax":
            return np.argmax(u, axis=-1)
        if kind == "box":
            return np.clip(u, np.asarray(self.action["low"]), np.asarray(self.action["high"]))
        return u

    def __repr__(self):
        return (f"Controller(variant={self.variant!r}, seed={self.seed}, "
                f"family={self.policy['family']!r}, {self.theta.size} parameters)")


def _entries(folder) -> list[dict]:
    path = Path(folder) / FILE
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path}: not a controllers file of format {FORMAT}")
    return data["controllers"]


def available(folder) -> list[tuple[str, int]]:
    """``(variant, seed)`` of every controller in ``folder``."""
    return [(e["variant"], e["seed"]) for e in _entries(folder)]


def load(folder, variant: str | None = None, seed: int | None = None) -> Controller:
    """The controller of ``variant`` and ``seed`` (default: the first of each) in ``folder``."""
    entries = _entries(folder)
    pick = [e for e in entries if (variant is None or e["variant"] == variant)
            and (seed is None or e["seed"] == seed)]
    if not pick:
        raise KeyError(f"no controller for variant={variant!r}, seed={seed!r} in {folder}; "
                       f"there are {available(folder)}")
    return Controller(pick[0])
