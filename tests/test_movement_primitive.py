"""The movement primitive (envs/movement_primitive.py): its basis, its reward from the zero
policy in closed form, a reaching primitive's reward growing during the episode, and the
parameter checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcem_jax.core.rollout import evaluate
from mcem_jax.envs import ParamError
from mcem_jax.envs.movement_primitive import N_BASIS, features
from mcem_jax.experiments.registry import get_env, get_policy

ENV = get_env("movement_primitive")
POLICY = get_policy(ENV)


def test_the_basis_is_normalised_and_peaks_at_its_centres():
    p = ENV.make_params()
    phi = jax.vmap(lambda t: features(t, p))(jnp.arange(101))
    np.testing.assert_allclose(np.asarray(phi.sum(1)), 1.0, rtol=1e-6)
    centres = np.round(np.linspace(0, 100, N_BASIS)).astype(int)
    assert list(np.asarray(jnp.argmax(phi[centres], 1))) == list(range(N_BASIS))


def test_the_zero_primitive_earns_the_closed_form_reward():
    p = ENV.make_params(goal=1.0, width=0.3)
    got = float(evaluate(ENV, POLICY, jnp.zeros(N_BASIS), jax.random.key(0), p, n=1, T=100)[0])
    np.testing.assert_allclose(got, 100 * np.exp(-0.5 / 0.3 ** 2), rtol=1e-5)


def test_a_reaching_primitive_earns_more_later_in_the_episode():
    p = ENV.make_params()
    theta = jnp.zeros(N_BASIS).at[0].set(1.4)           # move early, then stop
    state, obs = ENV.reset(jax.random.key(0), p)
    rewards = []
    for _ in range(40):
        state, obs, r, _ = ENV.step(state, POLICY.apply(theta, obs), jax.random.key(1), p)
        rewards.append(float(r[0]))
    assert rewards[30] > 10 * rewards[0] and max(rewards) <= 1.0


@pytest.mark.parametrize("field, value", [("width", 0.0), ("duration", -1.0), ("effort", -0.1),
                                          ("noise", -1.0)])
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ParamError, match=f"env.{field}"):
        ENV.check_params(ENV.make_params(**{field: value}))
