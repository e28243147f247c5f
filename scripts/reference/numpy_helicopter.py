"""The helicopter's MCEM iteration without JAX: NumPy vectorised over rollouts, and a Python loop
over rollouts and steps. ``scripts/bench.py`` times them beside the engine's update.

The simulator is a float64 port of ``envs/helicopter.py`` (the same equations; each state
component an ``(m,)`` row, the fastest form for NumPy). ``tests/test_numpy_helicopter.py``
checks it against the engine's step. One iteration is the engine's helicopter update's work
(``configs/fig3_11.toml``): ``m`` rollouts of ``T`` steps under the thesis's four
sub-controllers with per-step exploration, the four reward channels, a crash ends a rollout, and
the streaming E-step ``num_j = sum_t r_{t,k(j)} E_{t,j}``, ``den_k = sum_t r_{t,k} (t + 1)``
(the engine's MCEM also samples horizons and discounts, a few flops a step).
"""

from __future__ import annotations

import numpy as np

from mcem_jax.core.policies import _HELI_CHANNEL_OF
from mcem_jax.envs.helicopter import (DT, GRAVITY, MAX_POS, MAX_QUAT, MAX_RATE, MAX_VEL, MIN_QW,
                                      NOISE_BLEND, NOISE_MEMORY, NOISE_STD, SUBSTEPS)

CHANNEL = np.array(_HELI_CHANNEL_OF)
LIMITS = np.repeat([MAX_VEL, MAX_POS, MAX_RATE, MAX_QUAT], 3)[:, None]


def qmul(a, b):
    """Hamilton product of ``(x, y, z, w)`` quaternions, each a ``(4, m)`` array."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def conj(q):
    return np.stack([-q[0], -q[1], -q[2], q[3]])


def rotate(v, q):
    """``q v conj(q)`` of ``(3, m)`` vectors."""
    return qmul(qmul(q, np.concatenate([v, np.zeros_like(v[:1])])), conj(q))[:3]


def rotation_quaternion(v):
    angle = np.sqrt(np.sum(v * v, 0))
    small = angle < 1e-4
    half = v / 2.0
    safe = np.where(small, 1.0, angle)
    big = np.concatenate([v / safe * np.sin(safe / 2.0), np.cos(safe / 2.0)[None]])
    tiny = np.concatenate([half, np.sqrt(1.0 - np.sum(half * half, 0))[None]])
    return np.where(small, tiny, big)


def step(s: dict, action, gusts, wind=(0.0, 0.0)):
    """One 10 Hz step of the states ``s`` (a dict of ``(n, m)`` arrays) given ``(6, m)`` gust
    normals; returns the new state (the engine's ``step_with_gusts``)."""
    noise = NOISE_MEMORY * s["noise"] + NOISE_BLEND * gusts * NOISE_STD[:, None] * 2.0
    a = np.clip(action, -1.0, 1.0)
    vel, pos, rate, quat, crashed = s["vel"], s["pos"], s["rate"], s["quat"], s["crashed"]
    w = np.array([wind[0], wind[1], 0.0])[:, None] * np.ones_like(vel)
    for _ in range(SUBSTEPS):
        pos = pos + DT * vel
        uvw, wind_b = rotate(vel, conj(quat)), rotate(w, conj(quat))
        force = np.stack([-0.18 * (uvw[0] + wind_b[0]) + noise[0],
                          -0.43 * (uvw[1] + wind_b[1]) - 0.54 + noise[1],
                          -0.49 * uvw[2] - 42.15 * a[3] + noise[2]])
        vel = vel + DT * rotate(force, quat)
        vel[2] += DT * GRAVITY
        quat = qmul(quat, rotation_quaternion(DT * rate))
        rate = rate + DT * np.stack([-12.78 * rate[0] + 33.04 * a[0] + noise[3],
                                     -10.12 * rate[1] - 33.32 * a[1] + noise[4],
                                     -8.16 * rate[2] + 70.54 * a[2] + noise[5]])
        crashed = crashed | ((np.abs(pos[0]) > MAX_POS) | (np.abs(pos[1]) > MAX_POS)
                             | np.any(np.abs(vel) > MAX_VEL, 0)
                             | np.any(np.abs(rate) > MAX_RATE, 0) | (np.abs(quat[3]) < MIN_QW))
    return dict(vel=vel, pos=pos, rate=rate, quat=quat, noise=noise, crashed=crashed)


def observe(s: dict):
    """The 12 clipped observations, ``(12, m)``."""
    q = conj(s["quat"])
    obs = np.concatenate([rotate(s["vel"], q), rotate(s["pos"], q), s["rate"], s["quat"][:3]])
    return np.clip(obs, -LIMITS, LIMITS)


def channel_rewards(s: dict, obs):
    g = np.exp(-obs ** 2)
    r = np.stack([g[3] + g[0] + g[10], g[4] + g[1] + g[9], g[5] + g[2], g[11]])
    return np.where(s["crashed"], 0.0, r)


def policy(theta, obs):
    """The four sub-controllers; ``theta`` is ``(12, m)``."""
    wy, wroll, wv, wx, wpitch, wu, wyaw, wz, ww, ta, te, tc = theta
    u, v, w, x, y, z = obs[:6]
    qx, qy, qz = obs[9:12]
    return np.stack([-wy * y - wv * v - wroll * qx + ta, -wx * x - wu * u + wpitch * qy + te,
                     -wyaw * qz, wz * z + ww * w + tc])


def start(m: int) -> dict:
    z = np.zeros((3, m))
    return dict(vel=z, pos=z.copy(), rate=z.copy(), quat=np.array([0.0, 0, 0, 1])[:, None] * np.ones(m),
                noise=np.zeros((6, m)), crashed=np.zeros(m, bool))


def numpy_iteration(theta, sigma, m: int, T: int, rng: np.random.Generator):
    """One MCEM iteration of ``m`` rollouts of ``T`` steps, vectorised over rollouts."""
    theta, sigma = np.asarray(theta, float), np.asarray(sigma, float)
    s = start(m)
    obs = observe(s)
    alive = np.ones(m, bool)
    E = np.zeros((12, m))
    num, den = np.zeros(12), np.zeros(4)
    for t in range(T):
        eps = sigma[:, None] * rng.standard_normal((12, m))
        s = step(s, policy(theta[:, None] + eps, obs), rng.standard_normal((6, m)))
        obs = observe(s)
        E += eps
        r = channel_rewards(s, obs) * alive
        num += np.sum(r[CHANNEL] * E, 1)
        den += r.sum(1) * (t + 1)
        alive &= ~s["crashed"]
    return theta + num / (den[CHANNEL] + 1e-12)


def python_iteration(theta, sigma, m: int, T: int, rng: np.random.Generator):
    """The same with a Python loop over rollouts and steps (the thesis's code's shape): each
    step is the NumPy step above on one rollout."""
    theta, sigma = np.asarray(theta, float), np.asarray(sigma, float)
    num, den = np.zeros(12), np.zeros(4)
    for _ in range(m):
        s = start(1)
        obs = observe(s)
        E = np.zeros((12, 1))
        for t in range(T):
            eps = sigma[:, None] * rng.standard_normal((12, 1))
            s = step(s, policy(theta[:, None] + eps, obs), rng.standard_normal((6, 1)))
            obs = observe(s)
            E += eps
            r = channel_rewards(s, obs)
            num += np.sum(r[CHANNEL] * E, 1)
            den += r.sum(1) * (t + 1)
            if s["crashed"][0]:
                break
    return theta + num / (den[CHANNEL] + 1e-12)
