"""The environment protocol, checked on every registered environment (the built-ins and one the
tests register, tests/conftest.py): shapes and dtypes of reset and step, ``step ==
step_noise(noise(key))`` where the step is split, jit and vmap, non-negative rewards where
declared, determinism, and the default policy acting on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.envs import registered_envs
from mcem_jax.experiments.registry import get_policy
from mcem_jax.training.run import check_policy

# an MJX compile takes minutes on a CPU (its own tests cover it); the others run in the slow
# tier to keep the fast one short (the helicopter's variants share its dynamics; the
# helicopter's and the movement primitive's steps are checked fast in their own files)
SLOW = {"robba_mjx", "robba", "helicopter", "helicopter_channels", "helicopter_expcost",
        "movement_primitive"}
ENVS = [pytest.param(name, marks=pytest.mark.slow) if name in SLOW else name
        for name in sorted(registered_envs())]
T = 6


def episode(env, key, params, theta, explore=0.3, split=False):
    """``T`` steps of the default policy at ``theta`` (plus exploration), recorded; ``split``:
    each step as ``step_noise(noise(key))``."""
    policy = get_policy(env)
    step = (lambda s, a, k, p: env.step_noise(s, a, env.noise(k, p), p)) if split else env.step
    k0, k1 = jax.random.split(key)
    state, obs = env.reset(k0, params)

    def body(carry, k):
        state, obs = carry
        ka, ks = jax.random.split(k)
        eps = explore * jax.random.normal(ka, theta.shape)
        action = policy.apply(theta + eps, obs)
        state, obs2, reward, done = step(state, action, ks, params)
        return (state, obs2), (obs2, jnp.reshape(reward, (-1,)), done, action)

    _, out = jax.lax.scan(body, (state, obs), jax.random.split(k1, T))
    return obs, out


@pytest.mark.parametrize("name", ENVS)
def test_the_protocol_holds_for_every_registered_environment(name):
    env = registered_envs()[name]
    params = env.default_params()
    policy = get_policy(env)
    check_policy(env, policy)
    theta = jnp.asarray(policy.default_theta or np.zeros(policy.n_params), jnp.float32)

    run = jax.jit(lambda k: episode(env, k, params, theta))
    obs0, (obs, reward, done, action) = run(jax.random.key(1))
    assert obs0.shape == (env.obs_size,) and jnp.issubdtype(obs0.dtype, jnp.floating)
    assert obs.shape == (T, env.obs_size)
    assert reward.shape == (T, env.num_rewards) and jnp.issubdtype(reward.dtype, jnp.floating)
    assert done.shape == (T,) and done.dtype == jnp.bool_
    assert action.size == T * env.action_size
    assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(reward)))
    if env.nonnegative:
        assert np.all(np.asarray(reward) >= 0), "declared non-negative rewards"

    # deterministic in its key; vmap over keys gives each key's episode
    again = run(jax.random.key(1))
    jax.tree.map(np.testing.assert_array_equal, (obs0, obs, reward, done),
                 (again[0], *again[1][:3]))
    keys = jax.random.split(jax.random.key(2), 3)
    batched = jax.jit(jax.vmap(lambda k: episode(env, k, params, theta)))(keys)
    one = run(keys[1])
    np.testing.assert_allclose(batched[1][1][1], one[1][1], rtol=1e-5, atol=1e-6)

    # a split step is the composition of its draw and its transition: the episode flown by
    # split steps is the episode (one program more, not two: an MJX compile is a minute)
    if env.noise is not None:
        split = jax.jit(lambda k: episode(env, k, params, theta, split=True))(jax.random.key(1))
        # the same arithmetic compiled as two programs: equal to float32 rounding (MJX's
        # solver, fused differently, differs in the last digit)
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6),
                     (obs0, obs, reward, done, action), (split[0], *split[1]))


def test_the_test_environment_is_among_them():
    assert "quad" in registered_envs() and "quad" in [getattr(p, "values", [p])[0] if
                                                      not isinstance(p, str) else p for p in ENVS]
