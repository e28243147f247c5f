"""RobBa as an MJCF model simulated by MuJoCo MJX, with the analytic model's parameters traced.

The same robot as :mod:`.robba`, built independently from the same facts:
  * a body with a planar base (slide ``x``, slide ``z``, hinge ``pitch``). Its inertial is the
    body mass ``M`` at ``L`` above the axle, with ``J_psi = M L^2 / 3``;
  * one hinge ``wheel`` (both wheels together, relative to the body) with mass ``2 m`` and
    inertia ``m R^2``, a sphere of radius ``R`` touching the floor. Friction 1.5; the contact is
    stiff, ``solref = 0.004``;
  * the motors as one ``general`` actuator on the wheel hinge. It has gain ``2 K_t / R_m`` on
    the voltage and an affine bias ``-2 K_t K_b / R_m`` on the hinge's velocity (back-EMF). The
    hinge has ``armature = 2 n^2 J_m`` (the rotors) and ``damping = 2 f_m`` (the gears);
  * 10 MuJoCo steps of 2 ms (RK4) per 20 ms control period.

The environment ``robba_mjx`` takes :class:`.robba.RobBaParams`, traced like the analytic
model's: the MJCF is compiled once, at the nominal parameters, and each reset and step puts
the parameters' numbers into the MJX model's arrays (:func:`model_of`: masses, inertias, the
centre of mass, the wheel's radius, the motor's gain and back-EMF, armature, damping,
gravity), so ``[env.randomize]`` and test sets (``mcem-jax test``) reach the MJX robot as
they reach the analytic one, and many models are one compiled program. MuJoCo's constants
derived at compile time from the masses (``body_invweight0``, ``dof_invweight0``, which scale
the contact's regularisation) stay the nominal model's; ``tests/test_robba_mjx.py`` bounds
the difference against the MJCF rebuilt at the perturbed numbers. The wheel-floor friction
``f_w`` is not in the MJCF (its check refuses ``f_w != 0``). Sensing, the Kalman filter, the
pulse and the reward are :mod:`.robba`'s own functions, run on the state MJX reports; the
accelerometer reads MJX's accelerations.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from typing import Any, NamedTuple

from . import robba
from .base import Env, ParamError, register_env
from .robba import RobBaParams, RobBaState

N_FRAMES = 10             # MuJoCo steps per control period
TIMESTEP = robba.DT / N_FRAMES


def mjcf(p: RobBaParams = RobBaParams()) -> str:
    """The robot as MJCF, its numbers from ``p`` (see the module docstring)."""
    M, L, m, R = p.body_mass, p.L, p.wheel_mass, p.R
    J = M * L * L / 3
    return f"""
<mujoco model="robba">
  <option timestep="{TIMESTEP}" integrator="RK4" gravity="0 0 {-p.g}"/>
  <worldbody>
    <geom name="floor" type="plane" size="50 50 0.1" friction="1.5 0.005 0.0001"/>
    <body name="body" pos="0 0 {R}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <joint name="pitch" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 {L}" mass="{M}" diaginertia="{J} {J} {J}"/>
      <geom type="box" size="0.06 0.12 0.105" pos="0 0 0.105" contype="0" conaffinity="0"
            mass="0"/>
      <body name="wheels">
        <joint name="wheel" type="hinge" axis="0 1 0" armature="{2 * p.J_rotor}"
               damping="{2 * p.f_m}"/>
        <inertial pos="0 0 0" mass="{2 * m}" diaginertia="{m * R * R} {m * R * R} {m * R * R}"/>
        <geom type="sphere" size="{R}" mass="0" solref="0.004 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <general joint="wheel" biastype="affine" ctrllimited="false"
             gainprm="{2 * p.K_t / p.R_m}" biasprm="0 0 {-2 * p.K_t * p.K_b / p.R_m}"/>
  </actuator>
</mujoco>"""


def robot_state(pipeline_state):
    """``q = [theta, psi, theta', psi']`` of :mod:`.robba` from MJX (``theta`` = pitch + wheel)."""
    qp, qv = pipeline_state.qpos, pipeline_state.qvel
    return jnp.stack([qp[2] + qp[3], qp[2], qv[2] + qv[3], qv[2]])


@functools.lru_cache(maxsize=None)
def nominal_model():
    """The MJX model of the MJCF at the nominal parameters (importing MuJoCo takes a moment:
    built on first use)."""
    import mujoco
    from mujoco import mjx

    with jax.ensure_compile_time_eval():    # concrete arrays, even when first used in a trace
        return mjx.put_model(mujoco.MjModel.from_xml_string(mjcf(RobBaParams())))


WHEEL_GEOM, BODY, WHEELS, WHEEL_DOF = 2, 1, 2, 3     # indices in the MJCF above


def model_of(p: RobBaParams):
    """The nominal MJX model with ``p``'s mechanics in its arrays (traced ``p`` welcome)."""
    m0 = nominal_model()
    dtype = m0.body_mass.dtype
    f = lambda x: jnp.asarray(x, dtype)
    M, L, m, R = f(p.body_mass), f(p.L), f(p.wheel_mass), f(p.R)
    J, Jw = M * L * L / 3, m * R * R
    gain, back = 2 * f(p.K_t) / f(p.R_m), -2 * f(p.K_t) * f(p.K_b) / f(p.R_m)
    return m0.replace(
        body_mass=m0.body_mass.at[BODY].set(M).at[WHEELS].set(2 * m),
        body_subtreemass=m0.body_subtreemass.at[0].set(M + 2 * m).at[BODY].set(M + 2 * m)
        .at[WHEELS].set(2 * m),
        body_ipos=m0.body_ipos.at[BODY, 2].set(L),
        body_inertia=m0.body_inertia.at[BODY].set(jnp.stack([J, J, J]))
        .at[WHEELS].set(jnp.stack([Jw, Jw, Jw])),
        body_pos=m0.body_pos.at[BODY, 2].set(R),
        geom_size=m0.geom_size.at[WHEEL_GEOM, 0].set(R),
        geom_rbound=m0.geom_rbound.at[WHEEL_GEOM].set(R),
        dof_armature=m0.dof_armature.at[WHEEL_DOF].set(2 * f(p.J_rotor)),
        dof_damping=m0.dof_damping.at[WHEEL_DOF].set(2 * f(p.f_m)),
        actuator_gainprm=m0.actuator_gainprm.at[0, 0].set(gain),
        actuator_biasprm=m0.actuator_biasprm.at[0, 2].set(back),
        opt=m0.opt.replace(gravity=jnp.stack([f(0.0), f(0.0), -f(p.g)])))


class MJXState(NamedTuple):
    data: Any             # mujoco.mjx.Data
    robba: RobBaState     # the sensing and filtering state, as the analytic model's


def physics_init(model, tilt):
    """MJX data at rest with the body tilted by ``tilt`` (the wheel's angle 0)."""
    from mujoco import mjx

    data = mjx.make_data(model)
    qpos = jnp.zeros(model.nq, data.qpos.dtype).at[2].set(tilt).at[3].set(-tilt)
    return mjx.forward(model, data.replace(qpos=qpos))


def physics_step(model, data, v):
    """One 20 ms control period at voltage ``v``: :data:`N_FRAMES` MJX steps."""
    from mujoco import mjx

    data = data.replace(ctrl=jnp.reshape(v, (1,)).astype(data.ctrl.dtype))
    return jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, (), N_FRAMES)[0]


def reset(key, p: RobBaParams):
    sensing, obs = robba.reset(key, p)
    return MJXState(physics_init(model_of(p), sensing.q[1]), sensing), obs


def step_noise(state: MJXState, action, z, p: RobBaParams):
    """One period with its sensor draws ``z`` (:func:`.robba.sensor_noise`)."""
    sensing = state.robba
    v = robba.voltage(sensing, action, p)
    data = physics_step(model_of(p), state.data, v)
    q = robot_state(data).astype(sensing.q.dtype)
    accel = (data.qacc[0], data.qacc[1], data.qacc[2])          # x'', z'', psi''
    obs, kf, P, x_hat, v_hat, _ = robba.observe(sensing, q, v, z, p, accel)
    fallen = sensing.fallen | (jnp.abs(q[1]) > p.fall_angle)
    reward = jnp.where(fallen, 0.0, robba.step_reward(q, p))
    sensing = RobBaState(q, sensing.t + 1, sensing.bias, sensing.kick, kf, P, x_hat, v_hat,
                         fallen)
    return MJXState(data, sensing), obs, reward[None], fallen


def step(state: MJXState, action, key, p: RobBaParams):
    return step_noise(state, action, robba.sensor_noise(key, p), p)


def check_params(p: RobBaParams):
    robba.check_params(p)
    if p.f_w != 0:
        raise ParamError(f"env.f_w must be 0 for robba_mjx (the MJCF has no wheel-floor "
                         f"friction term), got {p.f_w}")


ROBBA_MJX = register_env(Env(
    name="robba_mjx", reset=reset, step=step, params_type=RobBaParams, obs_size=4,
    action_size=1, num_rewards=1, check_params=check_params, noise=robba.sensor_noise,
    step_noise=step_noise, policy=lambda env: robba.robba_state_feedback(),
    episode_length=robba.ROBBA.episode_length))
