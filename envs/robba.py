"""RobBa, the thesis's two-wheeled self-balancing robot (thesis §3.3): analytic model.

**Mechanics** (planar wheeled inverted pendulum, the NXTway-GS equations of Yamamoto, with
both wheels driven alike). ``theta`` is the wheels' angle to the vertical, ``psi`` the body's tilt
(positive leaning forward, towards +x), ``x = R theta``:

    E11 theta'' + E12 psi'' - M L R psi'^2 sin psi = F_theta
    E12 theta'' + E22 psi'' - M g L sin psi        = F_psi
    E11 = (2 m + M) R^2 + 2 J_w + 2 J_r,   E12 = M L R cos psi - 2 J_r,   E22 = M L^2 + J_psi + 2 J_r

with ``J_r = n^2 J_m`` each motor's rotor inertia seen at the wheel. **Motors** (one per wheel,
voltage ``v`` on both): ``alpha = K_t / R_m``, ``beta = K_t K_b / R_m + f_m`` (torque constant,
back-EMF constant and gear friction at the output shaft), and

    F_theta = 2 alpha v - 2 (beta + f_w) theta' + 2 beta psi',   F_psi = -2 alpha v + 2 beta theta' - 2 beta psi'.

The controller's voltage is saturated at +-12 V. Integration: RK4, ``substeps`` (4) per control
period ``dt`` (20 ms, 50 Hz), in ``lax.fori_loop``; the voltage is held over the period.

**Parameters** from RobBa's facts (thesis §3.3): 2 kg in all, wheels of 12 cm diameter, body
12 x 24 x 21 cm, 12 V motors of 152 RPM.
  * ``R = 0.06`` m (12 cm wheels).
  * ``m = 0.1`` kg per wheel (assumed; plastic hub and tyre), so the body is ``M = 1.8`` kg.
  * ``L = 0.1`` m, axle to the body's centre of mass: about half the 21 cm height (assumed
    uniform, axle at the bottom).
  * ``J_psi = M L^2 / 3``, the NXTway-GS convention; ``J_w = m R^2 / 2``, a disc.
  * ``R_m = 12 V / 5.5 A = 2.2`` ohm, from the stall current.
  * ``K_b = 12 V / (152 RPM = 15.9 rad/s) = 0.75`` V s/rad, from the no-load speed.
  * ``K_t = 2.6 N m / 5.5 A = 0.47`` N m/A, from the stall torque at the output. It is below
    ``K_b``: the gears' losses.
  * ``J_r = n^2 J_m = 2.5e-3`` kg m^2: a ratio ``n`` of about 50 (a motor of about 7500 RPM)
    with a rotor of 1e-6 kg m^2 (assumed, typical of that motor size).
  * ``f_m = 0.01`` N m s/rad (gear friction, assumed), ``f_w = 0`` (wheels on the floor).

**Sensing** as on the robot, each control period:
  * a gyroscope ``psi' + b + N(0, gyro_noise^2)``, with the bias ``b ~ N(0, gyro_bias^2)``
    drawn once per episode (ADXRS300-like);
  * a 2-axis accelerometer 10 cm up the body. It measures the specific force of that point
    (gravity *and* the body's own acceleration) plus ``N(0, accel_noise^2)`` per axis. Its raw
    angle is ``atan2(-a_forward, a_up)``;
  * a Kalman filter over ``[psi, b]``: the gyro drives the prediction, the accelerometer angle
    corrects it (``kf_q_angle``, ``kf_q_bias``, ``kf_r``);
  * encoders of 64 counts per wheel turn on the wheel-to-body angle ``theta - psi``. The
    position is ``x = R (counts * 2 pi / 64 + psi_hat)``, the velocity its difference over one
    period, low-passed (``vel_filter``).

The policy sees ``[psi_hat, psi'_hat, v_hat, x_hat]`` (rad, rad/s, m/s, m), or the true state
with ``true_state = True``.

**Task**: start upright (tilt ``N(0, start_tilt^2)``). At step ``kick_step`` (0.5 s) a pulse
of ``kick_steps`` periods (0.1 s) adds ``+-U(kick_min, kick_max)`` volts on top of the
saturated controller. That is a current pulse from the driver, of random size and sign. Reward
per step: ``exp(-(psi / tilt_unit)^2) + exp(-(v / vel_unit)^2)``, with ``psi`` in units of
``tilt_unit = 0.1`` rad and ``v`` in units of ``vel_unit = 0.1`` m/s (thesis eq 3.14:
``exp(-x1^2) + exp(-x3^2)`` in those units). The episode ends (``done``) when ``|psi| >
fall_angle`` (0.6 rad): the robot has fallen.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.policies import Policy, linear

from .base import Env, ParamError, register_env


class RobBaParams(NamedTuple):
    # mechanics and motors (see the module docstring for each value's source)
    g: float = 9.81
    wheel_mass: float = 0.1
    body_mass: float = 1.8
    R: float = 0.06
    L: float = 0.1
    J_rotor: float = 2.5e-3
    K_t: float = 0.47
    K_b: float = 0.75
    R_m: float = 2.2
    f_m: float = 0.01
    f_w: float = 0.0
    v_max: float = 12.0
    # sensing and filtering
    gyro_noise: float = 0.012        # rad/s, per sample
    gyro_bias: float = 0.02          # rad/s, sd of the per-episode bias
    accel_noise: float = 0.1         # m/s^2 per axis
    accel_height: float = 0.1        # m, accelerometer above the axle
    counts: float = 64.0             # encoder counts per wheel turn
    kf_q_angle: float = 1e-3         # rad^2/s
    kf_q_bias: float = 1e-5          # (rad/s)^2/s
    kf_r: float = 4e-3               # rad^2, accelerometer angle
    vel_filter: float = 0.3          # v_hat <- v_hat + vel_filter (dx/dt - v_hat)
    true_state: bool = False         # the policy sees the true state instead of the estimate
    # task
    start_tilt: float = 0.02         # rad
    kick_step: int = 25              # control period of the pulse's start (0.5 s)
    kick_steps: int = 5              # its length (0.1 s)
    kick_min: float = 6.0            # V
    kick_max: float = 12.0           # V
    tilt_unit: float = 0.1           # rad
    vel_unit: float = 0.1            # m/s
    fall_angle: float = 0.6          # rad


DT = 0.02                            # control period (50 Hz)
SUBSTEPS = 4                         # RK4 substeps per period (5 ms)


class RobBaState(NamedTuple):
    q: jax.Array          # (4,) theta, psi, theta', psi'
    t: jax.Array          # control periods so far
    bias: jax.Array       # gyro bias of this episode
    kick: jax.Array       # signed pulse voltage of this episode
    kf: jax.Array         # (2,) psi_hat, bias_hat
    P: jax.Array          # (2, 2) its covariance
    x_hat: jax.Array      # position estimate of the last period
    v_hat: jax.Array      # filtered velocity estimate
    fallen: jax.Array


def mass_matrix(psi, p: RobBaParams):
    E11 = (2 * p.wheel_mass + p.body_mass) * p.R ** 2 + 2 * (0.5 * p.wheel_mass * p.R ** 2) \
        + 2 * p.J_rotor
    E12 = p.body_mass * p.L * p.R * jnp.cos(psi) - 2 * p.J_rotor
    E22 = p.body_mass * p.L ** 2 + p.body_mass * p.L ** 2 / 3 + 2 * p.J_rotor
    return E11, E12, E22


def accelerations(q, v, p: RobBaParams):
    """``(theta'', psi'')`` at state ``q`` with voltage ``v`` on both motors."""
    _, psi, dth, dpsi = q
    alpha = p.K_t / p.R_m
    beta = p.K_t * p.K_b / p.R_m + p.f_m
    F_th = 2 * alpha * v - 2 * (beta + p.f_w) * dth + 2 * beta * dpsi
    F_psi = -2 * alpha * v + 2 * beta * dth - 2 * beta * dpsi
    E11, E12, E22 = mass_matrix(psi, p)
    r1 = F_th + p.body_mass * p.L * p.R * dpsi ** 2 * jnp.sin(psi)
    r2 = F_psi + p.body_mass * p.g * p.L * jnp.sin(psi)
    det = E11 * E22 - E12 * E12
    return (E22 * r1 - E12 * r2) / det, (E11 * r2 - E12 * r1) / det


def derivative(q, v, p):
    ddth, ddpsi = accelerations(q, v, p)
    return jnp.stack([q[2], q[3], ddth, ddpsi])


def integrate(q, v, p: RobBaParams, dt: float = DT, substeps: int = SUBSTEPS):
    """RK4 over one control period with the voltage held."""
    h = dt / substeps

    def rk4(_, q):
        k1 = derivative(q, v, p)
        k2 = derivative(q + 0.5 * h * k1, v, p)
        k3 = derivative(q + 0.5 * h * k2, v, p)
        k4 = derivative(q + h * k3, v, p)
        return q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return jax.lax.fori_loop(0, substeps, rk4, q)


def energy(q, p: RobBaParams):
    """Kinetic plus potential energy (conserved without motors' damping and friction)."""
    E11, E12, E22 = mass_matrix(q[1], p)
    kinetic = 0.5 * E11 * q[2] ** 2 + E12 * q[2] * q[3] + 0.5 * E22 * q[3] ** 2
    return kinetic + p.body_mass * p.g * p.L * jnp.cos(q[1])


def specific_force(q, ddx, ddz, ddpsi, p: RobBaParams):
    """``(up, forward)`` body-frame specific force at the accelerometer, ``accel_height`` up
    the body, from the axle's acceleration ``(ddx, ddz)`` and the body's ``ddpsi``: gravity
    and the body's own motion, both."""
    psi, dpsi = q[1], q[3]
    h = p.accel_height
    ax = ddx + h * (ddpsi * jnp.cos(psi) - dpsi ** 2 * jnp.sin(psi))
    az = ddz - h * (ddpsi * jnp.sin(psi) + dpsi ** 2 * jnp.cos(psi)) + p.g
    return ax * jnp.sin(psi) + az * jnp.cos(psi), ax * jnp.cos(psi) - az * jnp.sin(psi)


def accelerometer_angle(q, v, p: RobBaParams):
    """The accelerometer's noise-free ``(up, forward)`` reading in the analytic model."""
    ddth, ddpsi = accelerations(q, v, p)
    return specific_force(q, p.R * ddth, 0.0, ddpsi, p)


def kalman(kf, P, gyro, z, p: RobBaParams):
    """One predict (gyro) and correct (accelerometer angle ``z``) of ``[psi, bias]``."""
    F = jnp.array([[1.0, -DT], [0.0, 1.0]], kf.dtype)
    kf = jnp.stack([kf[0] + DT * (gyro - kf[1]), kf[1]])
    P = F @ P @ F.T + jnp.diag(jnp.stack([p.kf_q_angle, p.kf_q_bias]).astype(kf.dtype) * DT)
    S = P[0, 0] + p.kf_r
    K = P[:, 0] / S
    kf = kf + K * (z - kf[0])
    P = P - jnp.outer(K, P[0, :])
    return kf, P


class SensorNoise(NamedTuple):
    """One step's standard-normal sensor draws."""

    gyro: jax.Array     # ()
    accel: jax.Array    # (2,)  up, forward


def sensor_noise(key, params: RobBaParams = None) -> SensorNoise:
    """The draws :func:`observe` takes from ``key``."""
    k_g, k_a = jax.random.split(key)
    dtype = jnp.result_type(float)
    return SensorNoise(jax.random.normal(k_g, (), dtype), jax.random.normal(k_a, (2,), dtype))


def observe(state: RobBaState, q, v, z: SensorNoise, p: RobBaParams, accel=None):
    """Sensors and estimator after a period ending at ``q`` (voltage ``v`` applied), with the
    period's sensor draws ``z`` (:func:`sensor_noise`).

    ``accel``: the axle's and body's ``(ddx, ddz, ddpsi)`` for the accelerometer (default: this
    model's). Returns ``(obs, kf, P, x_hat, v_hat, raw accelerometer angle)``."""
    dtype = q.dtype
    gyro = q[3] + state.bias + p.gyro_noise * z.gyro.astype(dtype)
    up, fwd = accelerometer_angle(q, v, p) if accel is None else specific_force(q, *accel, p)
    na = p.accel_noise * z.accel.astype(dtype)
    z = jnp.arctan2(-(fwd + na[1]), up + na[0])
    kf, P = kalman(state.kf, state.P, gyro, z, p)
    turn = 2 * jnp.pi / p.counts
    counts = jnp.floor((q[0] - q[1]) / turn)
    x_hat = p.R * (counts * turn + kf[0])
    v_hat = state.v_hat + p.vel_filter * ((x_hat - state.x_hat) / DT - state.v_hat)
    estimate = jnp.stack([kf[0], gyro - kf[1], v_hat, x_hat])
    obs = jnp.where(p.true_state, true_observation(q, p), estimate)
    return obs, kf, P, x_hat, v_hat, z


def step_reward(q, p: RobBaParams):
    """``exp(-(psi / tilt_unit)^2) + exp(-(v / vel_unit)^2)``."""
    return (jnp.exp(-(q[1] / p.tilt_unit) ** 2)
            + jnp.exp(-(p.R * q[2] / p.vel_unit) ** 2))


def true_observation(q, p: RobBaParams):
    """``[tilt, tilt rate, velocity, displacement]`` of the true state."""
    return jnp.stack([q[1], q[3], p.R * q[2], p.R * q[0]])


def reset(key, params: RobBaParams):
    k_tilt, k_bias, k_size, k_sign = jax.random.split(key, 4)
    dtype = jnp.result_type(float)
    q = jnp.zeros((4,), dtype).at[1].set(params.start_tilt * jax.random.normal(k_tilt, (), dtype))
    size = jax.random.uniform(k_size, (), dtype, params.kick_min, params.kick_max)
    sign = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0).astype(dtype)
    # the filter starts from the accelerometer's angle at rest, the encoders from zero counts
    up, fwd = accelerometer_angle(q, jnp.zeros((), dtype), params)
    psi0 = jnp.arctan2(-fwd, up)
    turn = 2 * jnp.pi / params.counts
    x_hat = params.R * (jnp.floor((q[0] - q[1]) / turn) * turn + psi0)
    state = RobBaState(q=q, t=jnp.zeros((), jnp.int32),
                       bias=params.gyro_bias * jax.random.normal(k_bias, (), dtype),
                       kick=sign * size, kf=jnp.stack([psi0, jnp.zeros((), dtype)]),
                       P=jnp.diag(jnp.stack([jnp.asarray(1e-4, dtype),
                                             jnp.asarray(params.gyro_bias ** 2 + 1e-8, dtype)])),
                       x_hat=x_hat, v_hat=jnp.zeros((), dtype), fallen=jnp.zeros((), bool))
    zero = jnp.zeros((), dtype)
    obs = jnp.where(params.true_state, true_observation(q, params),
                    jnp.stack([psi0, zero, zero, x_hat]))
    return state, obs


def voltage(state: RobBaState, action, params: RobBaParams):
    """The motors' voltage: the saturated command plus the pulse while it lasts."""
    u = jnp.clip(jnp.reshape(action, ()), -params.v_max, params.v_max)
    kicking = (state.t >= params.kick_step) & (state.t < params.kick_step + params.kick_steps)
    return u + jnp.where(kicking, state.kick, 0.0)


def step_noise(state: RobBaState, action, z: SensorNoise, params: RobBaParams):
    """One 50 Hz period with its sensor draws ``z``."""
    v = voltage(state, action, params)
    q = integrate(state.q, v, params)
    obs, kf, P, x_hat, v_hat, _ = observe(state, q, v, z, params)
    fallen = state.fallen | (jnp.abs(q[1]) > params.fall_angle)
    reward = jnp.where(fallen, 0.0, step_reward(q, params))
    new = RobBaState(q, state.t + 1, state.bias, state.kick, kf, P, x_hat, v_hat, fallen)
    return new, obs, reward[None], fallen


def step(state: RobBaState, action, key, params: RobBaParams):
    return step_noise(state, action, sensor_noise(key, params), params)


def record(theta, keys, params: RobBaParams, T: int = 200) -> dict:
    """Episodes under ``v = theta^T obs``, one per key, every step recorded (true state):
    ``tilt``, ``tilt_hat`` (the filter's), ``accel_angle`` (the raw, noisy accelerometer
    angle), ``velocity``, ``position``, ``voltage`` (applied, pulse included), ``reward``,
    ``fallen``; each ``(n, T)``. Jit it (``T`` static)."""

    def one(key):
        state, obs = reset(key, params)

        def body(c, t):
            state, obs = c
            action = jnp.dot(theta, obs)
            v = voltage(state, action, params)
            k = jax.random.fold_in(key, t)
            state, obs, r, _ = step(state, action, k, params)
            up, fwd = accelerometer_angle(state.q, v, params)
            na = params.accel_noise * jax.random.normal(jax.random.fold_in(k, 1), (2,))
            out = dict(tilt=state.q[1], tilt_hat=state.kf[0],
                       accel_angle=jnp.arctan2(-(fwd + na[1]), up + na[0]),
                       velocity=params.R * state.q[2], position=params.R * state.q[0],
                       voltage=v, reward=r[0], fallen=state.fallen)
            return (state, obs), out

        return jax.lax.scan(body, (state, obs), jnp.arange(T))[1]

    return jax.vmap(one)(keys)


def check_params(p: RobBaParams):
    for name in ("wheel_mass", "body_mass", "R", "L", "K_t", "K_b", "R_m", "v_max", "counts",
                 "tilt_unit", "vel_unit", "fall_angle", "kf_r"):
        if not getattr(p, name) > 0:
            raise ParamError(f"env.{name} must be > 0, got {getattr(p, name)}")
    for name in ("J_rotor", "f_m", "f_w", "gyro_noise", "gyro_bias", "accel_noise", "kf_q_angle",
                 "kf_q_bias", "start_tilt", "kick_min", "kick_steps"):
        if getattr(p, name) < 0:
            raise ParamError(f"env.{name} must be >= 0, got {getattr(p, name)}")
    if p.kick_max < p.kick_min:
        raise ParamError(f"env.kick_max = {p.kick_max} must be >= env.kick_min = {p.kick_min}")
    if not 0 < p.vel_filter <= 1:
        raise ParamError(f"env.vel_filter must be in (0, 1], got {p.vel_filter}")


@functools.lru_cache(maxsize=None)
def robba_state_feedback() -> Policy:
    """RobBa's controller ``v = theta^T [tilt, tilt rate, velocity, displacement]`` (volts),
    started at the LQR gains of the linearised analytic model times :data:`DETUNE`."""
    start = tuple(float(g) for g in DETUNE * lqr_gains())
    return dataclasses.replace(linear(4), name="robba_state_feedback", default_theta=start)


ROBBA = register_env(Env(
    name="robba", reset=reset, step=step, params_type=RobBaParams, obs_size=4, action_size=1,
    num_rewards=1, check_params=check_params, noise=sensor_noise, step_noise=step_noise,
    policy=lambda env: robba_state_feedback(),
    episode_length=200))         # 4 s at 50 Hz, the thesis's rollouts (fig 3.15)


# --- the linearised model and LQR ---------------------------------------------------------------

def linearised(p: RobBaParams = RobBaParams(), dt: float = DT):
    """Discrete ``z' = A z + B v`` about upright rest, ``z = [psi, psi', x', x]`` (the policy's
    state), by finite differences of :func:`integrate` (float64)."""
    with jax.enable_x64(True):
        def f(z, v):
            q = jnp.stack([z[3] / p.R, z[0], z[2] / p.R, z[1]])
            q = integrate(q, v, p, dt)
            return jnp.stack([q[1], q[3], p.R * q[2], p.R * q[0]])

        z0 = jnp.zeros(4, jnp.float64)
        A = np.asarray(jax.jacfwd(f, 0)(z0, jnp.float64(0.0)))
        B = np.asarray(jax.jacfwd(f, 1)(z0, jnp.float64(0.0)))[:, None]
    return A, B


def continuous_growth_rate(p: RobBaParams = RobBaParams()) -> float:
    """The largest real part of the linearised continuous system's eigenvalues at zero volts."""
    with jax.enable_x64(True):
        J = np.asarray(jax.jacfwd(lambda q: derivative(q, jnp.float64(0.0), p))(
            jnp.zeros(4, jnp.float64)))
    return float(np.max(np.linalg.eigvals(J).real))


def lqr(A, B, Q, Rw, iterations: int = 5000):
    """Discrete LQR gain ``K`` (``v = -K z``) by iterating the Riccati equation."""
    P = Q.copy()
    for _ in range(iterations):
        K = np.linalg.solve(Rw + B.T @ P @ B, B.T @ P @ A)
        P_next = Q + A.T @ P @ (A - B @ K)
        if np.allclose(P_next, P, rtol=1e-12, atol=1e-12):
            break
        P = P_next
    return np.linalg.solve(Rw + B.T @ P @ B, B.T @ P @ A)


# LQR weights (Bryson's rule, 1 / the largest acceptable value squared): tilt 0.03 rad, tilt
# rate 0.5 rad/s, velocity 1 m/s, displacement 1 m; voltage 6 V. Tighter velocity and position
# weights make the controller chase the encoders' quantisation (a count is 5.9 mm, 0.29 m/s
# over one period) and shake the body on the estimated state.
LQR_Q = np.diag([1 / 0.03 ** 2, 1 / 0.5 ** 2, 1 / 1.0 ** 2, 1 / 1.0 ** 2])
LQR_R = np.array([[1 / 6.0 ** 2]])
DETUNE = 0.65         # the initial controller: the LQR gains times this factor


def lqr_gains(p: RobBaParams = RobBaParams()) -> np.ndarray:
    """``theta`` of the linear policy ``v = theta^T z`` from LQR (``theta = -K``)."""
    A, B = linearised(p)
    return -lqr(A, B, LQR_Q, LQR_R)[0]
