"""The MJX robot (envs/robba_mjx.py) against the analytic one, its traced parameters against
the MJCF rebuilt at the same numbers, and the engine running on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.envs.robba import DETUNE, RobBaParams, integrate, lqr_gains
from mcem_jax.envs.robba_mjx import mjcf, model_of, physics_init, physics_step, robot_state
from mcem_jax.experiments.evaluation import flights
from mcem_jax.experiments.registry import get_env, get_policy


def open_loop(model, tilt0, voltages):
    """``q`` after each control period at the given voltages, from rest at ``tilt0``."""
    def body(data, u):
        data = physics_step(model, data, u)
        return data, robot_state(data)
    return jax.lax.scan(body, physics_init(model, tilt0), voltages)[1]


# the robot at traced parameters from a tilt of 0.05 rad: one program for every parameter set
# (an MJX compile is tens of seconds)
traced_open_loop = jax.jit(lambda p, v: open_loop(model_of(p), 0.05, v))


@pytest.mark.slow
def test_open_loop_trajectories_agree_with_the_analytic_model():
    """From a tilt of 0.05 rad: 0.2 s at 0 V (it falls), then 0.2 s at +3 V (the wheels catch
    it). Tolerance: 0.01 rad of tilt and 2 mm of position over those 0.4 s (20 periods). The
    MJX wheel slips a little on its soft contact, which the analytic model does not."""
    tilt0 = 0.05
    voltages = jnp.array([0.0] * 10 + [3.0] * 10, jnp.float32)
    mjx_run = lambda v: traced_open_loop(RobBaParams(), v)

    @jax.jit
    def analytic_run(v):
        def body(q, u):
            q = integrate(q, u, RobBaParams())
            return q, q
        return jax.lax.scan(body, jnp.array([0.0, tilt0, 0.0, 0.0]), v)[1]

    a, b = np.asarray(mjx_run(voltages)), np.asarray(analytic_run(voltages))
    R = RobBaParams().R
    assert np.abs(a[:, 1] - b[:, 1]).max() < 0.01, np.abs(a[:, 1] - b[:, 1]).max()
    assert np.abs(R * (a[:, 0] - b[:, 0])).max() < 0.002
    assert b[9, 1] > 1.8 * tilt0 and b[-1, 1] < b[9, 1]       # it fell, then was caught


@pytest.mark.slow
def test_lqr_balances_the_mjx_robot_through_the_engine():
    env = get_env("robba_mjx")
    policy = get_policy(env)
    np.testing.assert_allclose(policy.default_theta, DETUNE * lqr_gains(), rtol=1e-6)
    fl = jax.jit(lambda th, k: flights(env, policy, th, k, env.params_type(), n=8, T=200))(
        jnp.asarray(lqr_gains(), jnp.float32), jax.random.key(3))
    summary = fl.summary()
    assert summary["crashes"] == 0, summary            # no fall, pulse included
    assert summary["mean"] > 250                       # of 400: balanced, little motion


@pytest.mark.slow
def test_traced_parameters_equal_the_mjcf_rebuilt_at_the_same_numbers():
    """The nominal MJX model with perturbed numbers put into its arrays (model_of) flies as the
    MJCF compiled at those numbers: 0.4 s open loop, within 1 mrad of tilt and 0.5 mm of
    position (MuJoCo's compile-time constants of the contact stay the nominal model's)."""
    import mujoco
    from mujoco import mjx

    p = RobBaParams(body_mass=2.1, wheel_mass=0.12, L=0.115, R=0.063, J_rotor=3e-3, K_t=0.42,
                    K_b=0.8, R_m=2.5, f_m=0.015, g=9.7)
    voltages = jnp.array([0.0] * 10 + [3.0] * 10, jnp.float32)
    traced = traced_open_loop(p, voltages)
    rebuilt = mjx.put_model(mujoco.MjModel.from_xml_string(mjcf(p)))
    built = jax.jit(lambda v: open_loop(rebuilt, 0.05, v))(voltages)
    a, b = np.asarray(traced), np.asarray(built)
    assert np.abs(a[:, 1] - b[:, 1]).max() < 1e-3, np.abs(a[:, 1] - b[:, 1]).max()
    assert np.abs(p.R * (a[:, 0] - b[:, 0])).max() < 5e-4
    nominal = np.asarray(traced_open_loop(RobBaParams(), voltages))
    assert traced_open_loop._cache_size() == 1          # the parameters are traced
    assert np.abs(nominal[:, 1] - a[:, 1]).max() > 10 * np.abs(a[:, 1] - b[:, 1]).max()


def test_the_mjx_robot_takes_randomised_parameters_and_refuses_wheel_friction():
    from mcem_jax.experiments.config import ConfigError, load_runs

    cfg = {"env": {"name": "robba_mjx", "randomize": {"body_mass": {"uniform": [1.6, 2.0]}}},
           "algo": {"name": "mcem", "rollouts": 4, "T_max": 5}, "train": {"eval_steps": 5}}
    run = load_runs(cfg)[0]
    assert run.hparams.env.dists["body_mass"].kind == "uniform"
    with pytest.raises(ConfigError, match="env.f_w must be 0 for robba_mjx"):
        load_runs({**cfg, "env": {"name": "robba_mjx", "f_w": 0.01}})
