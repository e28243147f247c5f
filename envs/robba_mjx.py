"""RobBa as an MJCF model simulated by MuJoCo MJX, offered through brax's ``Env`` interface.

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

The mechanics' parameters are baked into the model when it is built (``RobBaMJX(params)``).
Sensing, the Kalman filter, the pulse and the reward are :mod:`.robba`'s own functions. They
run on the state MJX reports, and the accelerometer reads MJX's accelerations. Through
:func:`.brax_adapter.from_brax` it is the environment ``robba_mjx``, learned like any other.
Its ``env`` table takes no parameters: they would not be traced.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import robba
from .base import register_env
from .brax_adapter import from_brax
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


def _brax_env_class():
    from brax.envs.base import PipelineEnv, State
    import mujoco
    from mujoco import mjx  # noqa: F401  (the "mjx" backend)

    class RobBaMJX(PipelineEnv):
        """``reset(rng) -> State`` and ``step(state, action) -> State``, brax style. The
        sensing state and the random key ride in ``State.info``."""

        def __init__(self, params: RobBaParams = RobBaParams(), **kwargs):
            from brax.io import mjcf as brax_mjcf

            self.params = params
            sys = brax_mjcf.loads(mjcf(params))
            super().__init__(sys=sys, backend="mjx", n_frames=N_FRAMES, **kwargs)
            self.model = mujoco.MjModel.from_xml_string(mjcf(params))

        def reset(self, rng) -> State:
            p = self.params
            k_robot, k_next = jax.random.split(rng)
            sensing, obs = robba.reset(k_robot, p)
            tilt = sensing.q[1]
            qpos = jnp.zeros(self.sys.nq).at[2].set(tilt).at[3].set(-tilt)   # wheel angle 0
            ps = self.pipeline_init(qpos, jnp.zeros(self.sys.nv))
            zero = jnp.zeros(())
            return State(ps, obs, zero, zero, {}, {"robba": sensing, "rng": k_next})

        def step(self, state: State, action) -> State:
            p = self.params
            sensing: RobBaState = state.info["robba"]
            k_obs, k_next = jax.random.split(state.info["rng"])
            v = robba.voltage(sensing, action, p)
            ps = self.pipeline_step(state.pipeline_state, jnp.reshape(v, (1,)))
            q = robot_state(ps)
            accel = (ps.qacc[0], ps.qacc[1], ps.qacc[2])          # x'', z'', psi''
            z = robba.sensor_noise(k_obs, p)
            obs, kf, P, x_hat, v_hat, _ = robba.observe(sensing, q, v, z, p, accel)
            fallen = sensing.fallen | (jnp.abs(q[1]) > p.fall_angle)
            reward = jnp.where(fallen, 0.0, robba.step_reward(q, p))
            sensing = RobBaState(q, sensing.t + 1, sensing.bias, sensing.kick, kf, P, x_hat,
                                 v_hat, fallen)
            return state.replace(pipeline_state=ps, obs=obs, reward=reward,
                                 done=fallen.astype(jnp.float32),
                                 info={"robba": sensing, "rng": k_next})

        @property
        def observation_size(self) -> int:
            return 4

        @property
        def action_size(self) -> int:
            return 1

    return RobBaMJX


@functools.lru_cache(maxsize=None)
def robba_mjx_env(params: RobBaParams = RobBaParams()):
    """The brax environment (built once per parameter set; importing brax takes seconds)."""
    return _brax_env_class()(params)


# the engine's environment ``robba_mjx`` (brax is imported when it is first reset or stepped)
ROBBA_MJX = register_env(from_brax(robba_mjx_env, "robba_mjx", obs_size=4, action_size=1,
                                   policy=lambda env: robba.robba_state_feedback(),
                                   nonnegative=True, episode_length=robba.ROBBA.episode_length))
