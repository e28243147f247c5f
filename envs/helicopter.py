"""Helicopter hovering: the RL-Competition simulator of an XCell Tempest (Abbeel, Coates & Ng).

A port of the original Java ``HelicopterState`` (thesis §3.2), checked step by
step against trajectories recorded from it (``tests/data/golden/helicopter``).

State: NED velocity, NED position, body angular rate ``(p, q, r)``,
orientation quaternion ``(x, y, z, w)`` and six filtered gust noises. One step
(10 Hz) first updates the gusts,
``noise_i = 0.8 noise_i + (1 - 0.8) * n_i * noise_std_i * 2`` with
``n_i ~ N(0, 1)``, then integrates 10 Euler substeps of ``dt = 0.01``:

1. ``pos += dt * vel``;
2. body force per mass from body velocity ``uvw = conj(q) vel q`` and wind
   ``(w_n, w_e, 0)`` in the body frame:
   ``fu = -0.18 (u + wind_u) + noise0``, ``fv = -0.43 (v + wind_v) - 0.54 + noise1``,
   ``fw = -0.49 w - 42.15 a3 + noise2``; ``vel += dt * (q f conj(q))``, ``vel_d += dt * 9.81``;
3. ``q = q * rot(dt * rate)`` (axis-angle; small-angle form below 1e-4 rad);
4. ``p += dt (-12.78 p + 33.04 a0 + noise3)``, ``q += dt (-10.12 q - 33.32 a1 + noise4)``,
   ``r += dt (-8.16 r + 70.54 a2 + noise5)``;
5. crash test, sticky: ``|pos_n| > 20``, ``|pos_e| > 20``, ``|vel_i| > 5``,
   ``|rate_i| > 4 * 3.1415`` or ``|q_w| < cos(15 deg)``. The original tests
   ``pos_e`` twice and ``pos_d`` never; so does this port.

Reward of a step: ``-(|vel|^2 + |pos|^2 + |rate|^2 + q_x^2 + q_y^2 + q_z^2)`` of the new
state; on a terminal step (a crash, or the 6000th step) it is instead
``-(3 * 20^2 + 3 * (4 * 3.1415)^2 + 3 * 5^2 + (1 - cos(15 deg)^2)) * (6000 - steps)``
with ``steps`` the steps taken including this one (so 0 on the 6000th step, as
in the original, which takes that step through the same branch).

Observation (12): body-frame velocity, body-frame position error, angular
rate, quaternion ``x, y, z``; clipped to 5, 20, 4 * 3.1415 and 1.

Actions (aileron, elevator, rudder, collective) are clipped to ``[-1, 1]``.
Constants are NumPy/Python floats, so the simulator runs in float64 when JAX's
x64 mode is on and in float32 otherwise.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.policies import helicopter_blocks

from .base import Env, ParamError, register_env

DT = 0.01
SUBSTEPS = 10
EPISODE_STEPS = 6000
NOISE_STD = np.array([0.1941, 0.2975, 0.6058, 0.1508, 0.2492, 0.0734])
NOISE_MEMORY = 0.8
NOISE_BLEND = 1.0 - 0.8            # 0.19999999999999996 in double precision, as the original
MAX_VEL, MAX_POS, MAX_RATE, MAX_QUAT = 5.0, 20.0, 4 * 3.1415, 1.0
MIN_QW = math.cos(30.0 * math.pi / 180.0 / 2.0)
CRASH_COST = 3 * MAX_POS ** 2 + 3 * MAX_RATE ** 2 + 3 * MAX_VEL ** 2 + (1.0 - MIN_QW ** 2)
GRAVITY = 9.81


class HeliState(NamedTuple):
    vel: jax.Array      # (3,) north, east, down (m/s)
    pos: jax.Array      # (3,) north, east, down (m)
    rate: jax.Array     # (3,) p, q, r (rad/s, body frame)
    quat: jax.Array     # (4,) x, y, z, w
    noise: jax.Array    # (6,) filtered gusts u, v, w, p, q, r
    steps: jax.Array    # () steps taken
    crashed: jax.Array  # () sticky crash flag

    def vector(self):
        """The 19 numbers of the original state (as in the golden files)."""
        return jnp.concatenate([self.vel, self.pos, self.rate, self.quat, self.noise])

    @staticmethod
    def from_vector(x, steps=0, crashed=False):
        x = jnp.asarray(x)
        return HeliState(x[0:3], x[3:6], x[6:9], x[9:13], x[13:19],
                         jnp.asarray(steps, jnp.int32), jnp.asarray(crashed))


class HelicopterParams(NamedTuple):
    wind_north: float = 0.0   # m/s; the competition's wind parameter in [-1, 1] times 5
    wind_east: float = 0.0
    cost_scale: float = 1.0   # "helicopter_expcost": reward exp(-cost / cost_scale)
    channel_scale: float = 1.0  # "helicopter_channels": exp(-(e / channel_scale)^2); thesis 1


def quat_mul(a, b):
    """Hamilton product of quaternions stored ``(x, y, z, w)``."""
    ax, ay, az, aw = a[0], a[1], a[2], a[3]
    bx, by, bz, bw = b[0], b[1], b[2], b[3]
    return jnp.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def quat_conj(q):
    return jnp.stack([-q[0], -q[1], -q[2], q[3]])


def rotate(v, q):
    """``v`` (body) rotated by ``q`` into the world: ``q v conj(q)``."""
    v4 = jnp.concatenate([v, jnp.zeros_like(v[:1])])
    return quat_mul(quat_mul(q, v4), quat_conj(q))[:3]


def express_in(v, q):
    """``v`` (world) expressed in the frame ``q``: ``conj(q) v q``, i.e. rotated by ``conj(q)``."""
    return rotate(v, quat_conj(q))


def rotation_quaternion(v):
    """The quaternion of rotation vector ``v`` (axis times angle)."""
    angle = jnp.sqrt(jnp.sum(v * v))
    small = angle < 1e-4
    half = v / 2.0
    small_q = jnp.concatenate([half, jnp.sqrt(1.0 - jnp.sum(half * half))[None]])
    safe = jnp.where(small, 1.0, angle)
    big_q = jnp.concatenate([v / safe * jnp.sin(safe / 2.0), jnp.cos(safe / 2.0)[None]])
    return jnp.where(small, small_q, big_q)


def _substep(state: HeliState, a, wind):
    vel, pos, rate, quat, noise = state.vel, state.pos, state.rate, state.quat, state.noise
    pos = pos + DT * vel
    uvw = express_in(vel, quat)
    wind_b = express_in(wind, quat)
    force = jnp.stack([
        -0.18 * (uvw[0] + wind_b[0]) + noise[0],
        -0.43 * (uvw[1] + wind_b[1]) - 0.54 + noise[1],
        -0.49 * uvw[2] - 42.15 * a[3] + noise[2],
    ])
    vel = vel + DT * rotate(force, quat)
    vel = vel.at[2].add(DT * GRAVITY)
    quat = quat_mul(quat, rotation_quaternion(DT * rate))
    rate = rate + DT * jnp.stack([
        -12.78 * rate[0] + 33.04 * a[0] + noise[3],
        -10.12 * rate[1] - 33.32 * a[1] + noise[4],
        -8.16 * rate[2] + 70.54 * a[2] + noise[5],
    ])
    # pos[1] twice and pos[2] never: the original's test, kept on purpose (module docstring)
    crash = ((jnp.abs(pos[0]) > MAX_POS) | (jnp.abs(pos[1]) > MAX_POS) | (jnp.abs(pos[1]) > MAX_POS)
             | jnp.any(jnp.abs(vel) > MAX_VEL) | jnp.any(jnp.abs(rate) > MAX_RATE)
             | (jnp.abs(quat[3]) < MIN_QW))
    return state._replace(vel=vel, pos=pos, rate=rate, quat=quat, crashed=state.crashed | crash)


def observe(state: HeliState):
    """The 12 observations, clipped to their ranges."""
    lim = np.repeat([MAX_VEL, MAX_POS, MAX_RATE, MAX_QUAT], 3)
    obs = jnp.concatenate([express_in(state.vel, state.quat), express_in(state.pos, state.quat),
                           state.rate, state.quat[:3]])
    return jnp.clip(obs, -lim, lim)


def cost(state: HeliState):
    """The competition's per-step cost (minus the reward) of a state."""
    return (jnp.sum(state.vel ** 2) + jnp.sum(state.pos ** 2) + jnp.sum(state.rate ** 2)
            + jnp.sum(state.quat[:3] ** 2))


def step_with_gusts(state: HeliState, action, gust_normals, params: HelicopterParams):
    """One 10 Hz step given the six standard-normal gust draws: ``(state, obs, reward, done)``."""
    dtype = state.vel.dtype
    # the constant in the state's dtype: a NumPy constant left to JAX's conversion is cached in
    # the dtype of the first trace, which breaks a later trace under jax.enable_x64
    std = jnp.asarray(NOISE_STD, dtype)
    noise = NOISE_MEMORY * state.noise + NOISE_BLEND * gust_normals * std * 2.0
    a = jnp.clip(jnp.asarray(action, dtype), -1.0, 1.0)
    wind = jnp.stack([jnp.asarray(params.wind_north, dtype), jnp.asarray(params.wind_east, dtype),
                      jnp.zeros((), dtype)])
    state = state._replace(noise=noise.astype(dtype))
    state = jax.lax.fori_loop(0, SUBSTEPS, lambda _, s: _substep(s, a, wind), state)
    state = state._replace(steps=state.steps + 1)
    return state, observe(state), competition_reward(state)[None], is_done(state)


def is_done(state: HeliState):
    """A crash, or the 6000th step."""
    return state.crashed | (state.steps >= EPISODE_STEPS)


def competition_reward(state: HeliState):
    """The competition's reward of the step that reached ``state`` (crash penalty included)."""
    penalty = -CRASH_COST * (EPISODE_STEPS - state.steps).astype(state.vel.dtype)
    return jnp.where(is_done(state), penalty, -cost(state))


def channel_rewards(state: HeliState, scale=1.0):
    """The thesis's four non-negative reward channels (eqs 3.9-3.12), 0 on a crash step.

    From the observation of ``state`` (body frame): longitudinal
    ``e^{-x^2} + e^{-u^2} + e^{-q_y^2}``, lateral ``e^{-y^2} + e^{-v^2} + e^{-q_x^2}``, main rotor
    ``e^{-z^2} + e^{-w^2}``, tail rotor ``e^{-q_z^2}``; the attitude errors are the quaternion's
    ``x, y, z`` (about half the roll, pitch and yaw angles), as the controller sees them.
    Each error ``e`` enters as ``e / scale`` (the thesis: ``scale = 1``).
    """
    o = observe(state) / jnp.asarray(scale, state.vel.dtype)
    g = jnp.exp(-o ** 2)
    r = jnp.stack([g[3] + g[0] + g[10], g[4] + g[1] + g[9], g[5] + g[2], g[11]])
    return jnp.where(state.crashed, 0.0, r)


def expcost_reward(state: HeliState, params: "HelicopterParams"):
    """``exp(-cost / cost_scale)`` of the competition's per-step cost, 0 on a crash step."""
    r = jnp.exp(-cost(state) / jnp.asarray(params.cost_scale, state.vel.dtype))
    return jnp.where(state.crashed, 0.0, r)[None]


def reset(key, params: HelicopterParams):
    """Hovering at the origin, level, at rest (the competition's start)."""
    dtype = jnp.result_type(float)
    z3 = jnp.zeros((3,), dtype)
    state = HeliState(z3, z3, z3, jnp.array([0.0, 0.0, 0.0, 1.0], dtype), jnp.zeros((6,), dtype),
                      jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    return state, observe(state)


def noise(key, params: HelicopterParams):
    """One step's six standard-normal gust draws."""
    return jax.random.normal(key, (6,), jnp.result_type(float))


def step(state, action, key, params: HelicopterParams):
    normals = jax.random.normal(key, (6,), state.vel.dtype)
    return step_with_gusts(state, action, normals, params)


def check_params(params: HelicopterParams):
    for name in ("wind_north", "wind_east"):
        if abs(getattr(params, name)) > 5.0:
            raise ParamError(f"env.{name} must be within [-5, 5] m/s (the competition's [-1, 1] "
                             f"times 5), got {getattr(params, name)}")
    for name in ("cost_scale", "channel_scale"):
        if not getattr(params, name) > 0:
            raise ParamError(f"env.{name} must be > 0, got {getattr(params, name)}")


def _env(name, num_rewards, reward_fn=None, channels=False, nonnegative=True):
    def rewarded(step_fn):
        if reward_fn is None:
            return step_fn

        def step_(state, action, key_or_noise, params):
            state, obs, _, done = step_fn(state, action, key_or_noise, params)
            return state, obs, reward_fn(state, params), done
        return step_

    return Env(name=name, reset=reset, step=rewarded(step), params_type=HelicopterParams,
               obs_size=12, action_size=4, num_rewards=num_rewards, check_params=check_params,
               score=lambda state, params: competition_reward(state), noise=noise,
               step_noise=rewarded(step_with_gusts),
               policy=lambda env: helicopter_blocks(channels=channels), nonnegative=nonnegative,
               episode_length=6000)     # the competition's episode: 10 minutes at 10 Hz


# The simulator with the competition's reward (negative: for scoring, and for methods that do
# not need non-negative rewards); the thesis's four channels; a one-channel exp(-cost).
HELICOPTER = register_env(_env("helicopter", 1, nonnegative=False))
HELICOPTER_CHANNELS = register_env(_env(
    "helicopter_channels", 4, lambda state, params: channel_rewards(state, params.channel_scale),
    channels=True))
HELICOPTER_EXPCOST = register_env(_env("helicopter_expcost", 1, expcost_reward))
