"""Policy families beyond linear (mcem_jax/core/policies.py, issue 33 item 1): the MLP's flat layout
and start, the radial features' centres and widths, every method learning through them, and
each bad option one line with exit code 2."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_one_line_refusal

from mcem_jax.core.policies import mlp, mlp_shapes, rbf, rbf_centres
from mcem_jax.experiments.config import load_runs
from mcem_jax.training.loop import train


def test_the_mlp_is_its_flat_layers_and_starts_at_zero_output():
    pol = mlp(3, 2, hidden=(4, 5), activation="tanh", squash="none")
    shapes = mlp_shapes(3, 2, (4, 5))
    assert shapes == ((4, 3), (5, 4), (2, 5))
    assert pol.n_params == sum(o * i + o for o, i in shapes) == 16 + 25 + 12
    rng = np.random.default_rng(0)
    theta, x = rng.normal(size=pol.n_params), rng.normal(size=3)
    h, k = x, 0
    for j, (o, i) in enumerate(shapes):          # the layout written out: W row-major, then b
        W, b = theta[k:k + o * i].reshape(o, i), theta[k + o * i:k + o * i + o]
        k += o * i + o
        h = W @ h + b
        h = np.tanh(h) if j < 2 else h
    got = np.asarray(pol.apply(jnp.asarray(theta, jnp.float32), jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(got, h, rtol=1e-5, atol=1e-6)
    start = np.asarray(pol.default_theta)
    assert np.abs(start[:16 + 25]).max() > 0                      # hidden layers drawn
    np.testing.assert_array_equal(np.asarray(pol.apply(jnp.asarray(start), jnp.ones(3))), 0.0)
    assert mlp(3, 2, (4, 5), seed=0).default_theta == pol.default_theta
    assert mlp(3, 2, (4, 5), seed=1).default_theta != pol.default_theta
    bounded = mlp(3, 1, (4,), squash="tanh", bound=0.3)
    big = jnp.full((bounded.n_params,), 10.0)
    assert abs(float(bounded.apply(big, jnp.ones(3))[0])) <= 0.3 + 1e-6


def test_radial_features_cover_the_box_and_normalise():
    C = rbf_centres([-1.0, 0.0], [1.0, 2.0], 3)
    assert C.shape == (9, 2) and C.min(0).tolist() == [-1.0, 0.0] and C.max(0).tolist() == [1, 2]
    pol = rbf(2, 1, C, [1.0, 1.0], normalize=True, bias=True)
    assert pol.n_params == 10
    x = jnp.array([0.2, 1.1])
    # with every weight 1 but the bias', a normalised feature vector sums to 1
    theta = jnp.ones(10).at[-1].set(0.0)
    np.testing.assert_allclose(float(pol.apply(theta, x)[0]), 1.0, rtol=1e-5)
    one = jnp.zeros(10).at[4].set(1.0)            # the centre (0, 1): exp(-(0.2^2 + 0.1^2) / 2)
    raw = rbf(2, 1, C, [1.0, 1.0], normalize=False, bias=False)
    np.testing.assert_allclose(float(raw.apply(one[:9], x)[0]), np.exp(-0.5 * 0.05), rtol=1e-5)
    drawn = rbf_centres([0.0] * 4, [1.0] * 4, 7, "random", seed=3)
    assert drawn.shape == (7, 4) and 0 <= drawn.min() and drawn.max() <= 1
    np.testing.assert_array_equal(drawn, rbf_centres([0.0] * 4, [1.0] * 4, 7, "random", seed=3))


@pytest.mark.parametrize("algo", ["mcem", "power", "evosax:CMA_ES"])
@pytest.mark.parametrize("policy", [{"name": "mlp", "hidden": [6]},
                                    {"name": "rbf", "n": 4, "low": -1.5, "high": 1.5}])
def test_every_method_learns_the_synthetic_problem_through_them(algo, policy):
    cfg = {"env": {"name": "synthetic"}, "policy": policy,
           "algo": {"name": algo, "rollouts": 40, "sigma": 0.3,
                    **({"T_max": 60, "exploration": "episode"} if algo == "mcem" else
                       {"H": 60, "exploration": "episode"} if algo == "power" else {"H": 60})},
           "train": {"iterations": 20, "seeds": 2, "eval_rollouts": 4, "eval_steps": 60}}
    res = train(load_runs(cfg)[0], progress=False)
    y = res["eval_return"]
    assert y[:, -1].mean() > y[:, 0].mean() + 10, y[:, [0, -1]]      # seeded: deterministic


def test_an_mlp_of_ten_thousand_parameters_updates_in_one_program():
    cfg = {"env": {"name": "synthetic", "width": 1.0},       # a reward everywhere
           "policy": {"name": "mlp", "hidden": [96, 96]},
           "algo": {"name": "power", "rollouts": 16, "H": 20, "sigma": 0.01},
           "train": {"iterations": 2, "seeds": 1, "eval_rollouts": 2, "eval_steps": 20}}
    run = load_runs(cfg)[0]
    assert run.policy.n_params == 96 * 2 + 96 + 96 * 96 + 96 + 96 + 1 > 9_000
    res = train(run, progress=False)
    assert np.all(np.isfinite(res["theta"][:, -1]))
    assert not np.array_equal(res["theta"][:, -1], res["theta"][:, 0])


@pytest.mark.parametrize("policy, message", [
    ({"name": "mlp", "hidden": []}, "policy.hidden must be a non-empty list"),
    ({"name": "mlp", "hidden": [8, 0]}, "policy.hidden must be a positive integer"),
    ({"name": "mlp", "hidden": [8.5]}, "policy.hidden must be a positive integer"),
    ({"name": "mlp", "activation": "sigmoid"}, "policy.activation must be one of"),
    ({"name": "mlp", "squash": "sigmoid"}, "policy.squash must be one of"),
    ({"name": "mlp", "bound": -1.0}, "policy.bound must be a positive number"),
    ({"name": "mlp", "seed": 1.5}, "policy.seed must be an integer"),
    ({"name": "mlp", "layers": 2}, "unknown key 'policy.layers'"),
    ({"name": "rbf", "n": 0}, "policy.n must be a positive integer"),
    ({"name": "rbf", "centres": "hex"}, "policy.centres must be one of"),
    ({"name": "rbf", "low": 1.0, "high": -1.0}, "policy.low must be below policy.high"),
    ({"name": "rbf", "low": [0.0]}, "policy.low must be a number or a list of 2"),
    ({"name": "rbf", "n": 400}, "too many; use centres"),
    ({"name": "rbf", "width": 0.0}, "policy.width must be a positive number"),
    ({"name": "rbf", "normalize": 1}, "policy.normalize must be true or false"),
])
def test_bad_options_are_one_line_and_exit_2(tmp_path, capsys, policy, message):
    cfg = {"env": {"name": "synthetic"}, "policy": policy}
    assert_one_line_refusal(cfg, message, tmp_path, capsys)


def test_the_policies_are_pure_and_jit_and_vmap_over_parameters():
    pol = mlp(4, 1, (8,))
    thetas = jax.random.normal(jax.random.key(0), (5, pol.n_params))
    out = jax.jit(jax.vmap(pol.apply, in_axes=(0, None)))(thetas, jnp.ones(4))
    assert out.shape == (5, 1)
    np.testing.assert_allclose(np.asarray(out[2]), np.asarray(pol.apply(thetas[2], jnp.ones(4))),
                               rtol=1e-5)


def test_the_default_block_of_draws_shrinks_for_large_policies_only():
    from mcem_jax.core.rollout import auto_block

    assert auto_block(100, 4096, 12) == auto_block(100, 4096) == 50     # the thesis's sizes
    assert auto_block(100, 64, 2) == 50 and auto_block(100, 2 ** 16, 2) == 32
    assert auto_block(100, 1024, 10_001) == 1                           # 40 MB a step, not 2 GB
    assert auto_block(100, 64, 10_001) == 26
