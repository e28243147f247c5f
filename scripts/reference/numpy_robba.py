"""RobBa's MCEM iteration without JAX: NumPy vectorised over rollouts, and a Python loop over
rollouts and steps. ``scripts/bench.py`` times them beside the engine's update.

A float64 port of the analytic model in ``envs/robba.py`` (mechanics with RK4, motors, the
pulse, gyroscope, accelerometer, Kalman filter, encoders; each quantity an ``(m,)`` row).
``tests/test_numpy_robba.py`` checks it against the engine's step. One iteration is the work of
the engine's RobBa update (``configs/robba.toml``) less its rollout reuse: ``m`` rollouts of
``T`` steps under ``v = (theta + eps)^T obs`` with exploration once per episode, a fall ends a
rollout, and the streaming E-step ``num = sum_t r_t E``, ``den = sum_t r_t (t + 1)``.
"""

from __future__ import annotations

import numpy as np

from mcem_jax.envs.robba import DT, SUBSTEPS, RobBaParams

P = RobBaParams()


def accelerations(q, v, p=P):
    _, psi, dth, dpsi = q
    alpha = p.K_t / p.R_m
    beta = p.K_t * p.K_b / p.R_m + p.f_m
    F_th = 2 * alpha * v - 2 * (beta + p.f_w) * dth + 2 * beta * dpsi
    F_psi = -2 * alpha * v + 2 * beta * dth - 2 * beta * dpsi
    E11 = (2 * p.wheel_mass + p.body_mass) * p.R ** 2 + p.wheel_mass * p.R ** 2 + 2 * p.J_rotor
    E12 = p.body_mass * p.L * p.R * np.cos(psi) - 2 * p.J_rotor
    E22 = p.body_mass * p.L ** 2 * (4 / 3) + 2 * p.J_rotor
    r1 = F_th + p.body_mass * p.L * p.R * dpsi ** 2 * np.sin(psi)
    r2 = F_psi + p.body_mass * p.g * p.L * np.sin(psi)
    det = E11 * E22 - E12 * E12
    return (E22 * r1 - E12 * r2) / det, (E11 * r2 - E12 * r1) / det


def derivative(q, v):
    ddth, ddpsi = accelerations(q, v)
    return np.stack([q[2], q[3], ddth, ddpsi])


def integrate(q, v):
    h = DT / SUBSTEPS
    for _ in range(SUBSTEPS):
        k1 = derivative(q, v)
        k2 = derivative(q + 0.5 * h * k1, v)
        k3 = derivative(q + 0.5 * h * k2, v)
        k4 = derivative(q + h * k3, v)
        q = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return q


def accelerometer(q, v, p=P):
    """The noise-free ``(up, forward)`` specific force at the accelerometer."""
    ddth, ddpsi = accelerations(q, v)
    psi, dpsi, h = q[1], q[3], p.accel_height
    ax = p.R * ddth + h * (ddpsi * np.cos(psi) - dpsi ** 2 * np.sin(psi))
    az = -h * (ddpsi * np.sin(psi) + dpsi ** 2 * np.cos(psi)) + p.g
    return ax * np.sin(psi) + az * np.cos(psi), ax * np.cos(psi) - az * np.sin(psi)


def start(m: int, rng: np.random.Generator, p=P) -> dict:
    """``m`` episodes' start: the tilt, gyro bias and pulse drawn, the filter at rest."""
    q = np.zeros((4, m))
    q[1] = p.start_tilt * rng.standard_normal(m)
    bias = p.gyro_bias * rng.standard_normal(m)
    kick = rng.uniform(p.kick_min, p.kick_max, m) * np.where(rng.random(m) < 0.5, 1.0, -1.0)
    up, fwd = accelerometer(q, np.zeros(m))
    psi0 = np.arctan2(-fwd, up)
    turn = 2 * np.pi / p.counts
    x_hat = p.R * (np.floor((q[0] - q[1]) / turn) * turn + psi0)
    P0 = np.zeros((2, 2, m))
    P0[0, 0], P0[1, 1] = 1e-4, p.gyro_bias ** 2 + 1e-8
    s = dict(q=q, t=0, bias=bias, kick=kick, kf=np.stack([psi0, np.zeros(m)]), P=P0,
             x_hat=x_hat, v_hat=np.zeros(m), fallen=np.zeros(m, bool))
    return s, np.stack([psi0, np.zeros(m), np.zeros(m), x_hat])


def step(s: dict, action, gyro_z, accel_z, p=P):
    """One 50 Hz period given the sensor draws (``(m,)`` and ``(2, m)`` standard normals)."""
    kicking = p.kick_step <= s["t"] < p.kick_step + p.kick_steps
    v = np.clip(action, -p.v_max, p.v_max) + (s["kick"] if kicking else 0.0)
    q = integrate(s["q"], v)
    gyro = q[3] + s["bias"] + p.gyro_noise * gyro_z
    up, fwd = accelerometer(q, v)
    z = np.arctan2(-(fwd + p.accel_noise * accel_z[1]), up + p.accel_noise * accel_z[0])
    # Kalman filter over [psi, bias]: F = [[1, -DT], [0, 1]]
    kf0 = s["kf"][0] + DT * (gyro - s["kf"][1])
    kf1 = s["kf"][1]
    (p00, p01), (p10, p11) = s["P"]
    a00 = p00 - DT * (p10 + p01) + DT * DT * p11 + p.kf_q_angle * DT
    a01 = p01 - DT * p11
    a10 = p10 - DT * p11
    a11 = p11 + p.kf_q_bias * DT
    S = a00 + p.kf_r
    k0, k1 = a00 / S, a10 / S
    innovation = z - kf0
    kf = np.stack([kf0 + k0 * innovation, kf1 + k1 * innovation])
    Pn = np.stack([np.stack([a00 - k0 * a00, a01 - k0 * a01]),
                   np.stack([a10 - k1 * a00, a11 - k1 * a01])])
    turn = 2 * np.pi / p.counts
    x_hat = p.R * (np.floor((q[0] - q[1]) / turn) * turn + kf[0])
    v_hat = s["v_hat"] + p.vel_filter * ((x_hat - s["x_hat"]) / DT - s["v_hat"])
    obs = np.stack([kf[0], gyro - kf[1], v_hat, x_hat])
    fallen = s["fallen"] | (np.abs(q[1]) > p.fall_angle)
    reward = np.where(fallen, 0.0, np.exp(-(q[1] / p.tilt_unit) ** 2)
                      + np.exp(-(p.R * q[2] / p.vel_unit) ** 2))
    new = dict(q=q, t=s["t"] + 1, bias=s["bias"], kick=s["kick"], kf=kf, P=Pn, x_hat=x_hat,
               v_hat=v_hat, fallen=fallen)
    return new, obs, reward


def numpy_iteration(theta, sigma, m: int, T: int, rng: np.random.Generator):
    """One MCEM iteration of ``m`` rollouts of ``T`` steps, vectorised over rollouts."""
    theta, sigma = np.asarray(theta, float), np.asarray(sigma, float)
    s, obs = start(m, rng)
    eps = sigma[:, None] * rng.standard_normal((4, m))          # once per episode
    gains = theta[:, None] + eps
    alive = np.ones(m, bool)
    num, den = np.zeros(4), 0.0
    for t in range(T):
        s, obs, r = step(s, np.sum(gains * obs, 0), rng.standard_normal(m),
                         rng.standard_normal((2, m)))
        r = r * alive
        num += np.sum(r * eps, 1) * (t + 1)    # E_t = (t + 1) eps under episode exploration
        den += r.sum() * (t + 1)
        alive &= ~s["fallen"]
    return theta + num / (den + 1e-12)


def python_iteration(theta, sigma, m: int, T: int, rng: np.random.Generator):
    """The same with a Python loop over rollouts and steps: the NumPy step on one rollout."""
    theta, sigma = np.asarray(theta, float), np.asarray(sigma, float)
    num, den = np.zeros(4), 0.0
    for _ in range(m):
        s, obs = start(1, rng)
        eps = sigma[:, None] * rng.standard_normal((4, 1))
        gains = theta[:, None] + eps
        for t in range(T):
            s, obs, r = step(s, np.sum(gains * obs, 0), rng.standard_normal(1),
                             rng.standard_normal((2, 1)))
            num += np.sum(r * eps, 1) * (t + 1)
            den += r.sum() * (t + 1)
            if s["fallen"][0]:
                break
    return theta + num / (den + 1e-12)
