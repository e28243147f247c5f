"""RobBa's analytic model: it falls the right way at the linearised rate, conserves energy
without losses, its Kalman filter beats the raw accelerometer, LQR balances it through the
pulse, and the detuned start leaves learning something to do."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.envs.robba import (DETUNE, ROBBA, RobBaParams, continuous_growth_rate, energy,
                                 integrate, lqr_gains, record)
from mcem_jax.experiments.config import load_runs
from mcem_jax.experiments.registry import get_policy

P = RobBaParams()


def free_fall(p, q0, periods, substeps=4):
    with jax.enable_x64(True):
        q = jnp.asarray(q0, jnp.float64)
        out = [q]
        for _ in range(periods):
            q = integrate(q, jnp.float64(0.0), p, substeps=substeps)
            out.append(q)
        return np.asarray(jnp.stack(out))


def test_with_zero_voltage_it_falls_forward_at_the_linearised_rate():
    lam = continuous_growth_rate(P)
    assert 3.0 < lam < 12.0        # a 10 cm pendulum with back-EMF damping: about 6 /s
    qs = free_fall(P, [0.0, 1e-4, 0.0, 0.0], 25)
    tilt = qs[:, 1]
    assert np.all(np.diff(tilt) > 0)                     # forward, and faster and faster
    t = np.arange(len(tilt)) * 0.02
    late = slice(10, 25)                                 # the slow mode has died out
    rate = np.polyfit(t[late], np.log(tilt[late]), 1)[0]
    assert abs(rate - lam) / lam < 0.05, (rate, lam)
    back = free_fall(P, [0.0, -1e-4, 0.0, 0.0], 10)
    np.testing.assert_allclose(back[:, 1], -qs[:11, 1], rtol=1e-9)   # mirror symmetry


@pytest.mark.slow
def test_energy_is_conserved_without_motor_losses_and_friction():
    lossless = P._replace(K_t=0.0, f_m=0.0, f_w=0.0)
    drift = {}
    for substeps in (4, 40):
        qs = free_fall(lossless, [0.0, 0.3, 1.0, -0.5], 30, substeps)
        with jax.enable_x64(True):
            E = np.asarray(jax.vmap(lambda q: energy(q, lossless))(jnp.asarray(qs)))
        drift[substeps] = np.abs(E - E[0]).max() / abs(E[0])
    assert np.abs(qs[:, 1]).max() > 1.0                  # it really moved (fell over)
    # what drift there is is RK4's truncation error: 4th order in the substep
    assert drift[4] < 1e-4 and drift[40] < 1e-8 and drift[4] / drift[40] > 1e3, drift
    lossy = free_fall(P, [0.0, 0.3, 1.0, -0.5], 30)
    with jax.enable_x64(True):
        E = np.asarray(jax.vmap(lambda q: energy(q, P))(jnp.asarray(lossy)))
    assert np.all(np.diff(E) < 1e-9)                     # back-EMF and gears only dissipate


def episodes(theta, n, params=P, T=200):
    rec = jax.jit(record, static_argnums=3)(jnp.asarray(theta, jnp.float32),
                                            jax.random.split(jax.random.key(42), n), params, T)
    return [np.asarray(rec[k]) for k in ("tilt", "tilt_hat", "accel_angle", "reward", "fallen")]


@pytest.mark.slow
def test_kalman_filter_tilt_is_accurate_and_beats_the_raw_accelerometer():
    tilt, kf, raw, _, fallen = episodes(lqr_gains(P), 20)
    assert not fallen.any()
    kf_rmse = np.sqrt(np.mean((kf - tilt) ** 2))
    raw_rmse = np.sqrt(np.mean((raw - tilt) ** 2))
    assert kf_rmse < 0.025, kf_rmse                    # the stated bound: 0.025 rad (1.4 deg)
    assert kf_rmse < 0.5 * raw_rmse, (kf_rmse, raw_rmse)


@pytest.mark.slow
def test_lqr_balances_through_the_pulse_and_the_detuned_start_does_not_always():
    tilt, _, _, reward, fallen = episodes(lqr_gains(P), 40)
    assert not fallen[:, -1].any()
    assert np.abs(tilt[:, 100:]).max() < 0.1            # balanced for the last 2 s
    _, _, _, detuned_reward, detuned_fallen = episodes(DETUNE * lqr_gains(P), 40)
    assert 0 < detuned_fallen[:, -1].sum() < 40          # learning has something to do
    assert detuned_reward.sum(1).mean() < reward.sum(1).mean()
    # the true-state switch: the same controller on the true state barely tilts
    tilt_true = episodes(lqr_gains(P), 10, P._replace(true_state=True))[0]
    assert np.abs(tilt_true[:, 100:]).max() < np.abs(tilt[:, 100:]).max()


def test_robba_configs_start_at_the_detuned_lqr_controller():
    run = load_runs({"env": {"name": "robba"}, "algo": {"rollouts": 4, "T_max": 20},
                     "train": {"iterations": 1, "seeds": 1, "eval_steps": 20}})[0]
    np.testing.assert_allclose(run.theta0, DETUNE * lqr_gains(P), rtol=1e-6)
    assert get_policy(ROBBA).n_params == 4
    with pytest.raises(Exception, match="kick_max"):
        load_runs({"env": {"name": "robba", "kick_min": 5.0, "kick_max": 1.0}})
