"""Finite-difference policy gradients (thesis eqs 1.15-1.16), the perturbations as one batch.

Each iteration draws ``K`` perturbations ``dtheta_k = sigma * z_k``, ``z_k ~ N(0, I)``, and flies
``theta`` and every ``theta + dtheta_k`` once, without exploration, all with the same
environment key (common random numbers: the differences see the same noise). Then

    dJ_k = J(theta + dtheta_k) - J(theta)                          (eq 1.15)
    g_FD = (dTheta^T dTheta)^-1 dTheta^T dJ                        (eq 1.16, least squares)

and an optax step along ``g_FD``. ``K + 1`` rollouts per iteration; the step size ``sigma`` is
traced (``algo.sigma``), so is the learning rate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mcem_jax.core.base import Algorithm, Method, Plan, register_method
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.methods.baselines.black_box import Proposal, make_black_box, per_parameter
from mcem_jax.methods.baselines.gradients import (PGConfig, PGHParams, PGState, build_pg,
                                                  check_pg_config, finish, pg_init, pg_options)
from mcem_jax.methods.baselines.optim import make_optimizer


def fd_gradient(d_theta, J):
    """``g_FD = (dTheta^T dTheta)^-1 dTheta^T dJ`` from the returns ``J`` ``(K + 1,)`` of
    ``theta`` (first) and of ``theta + dTheta_k``."""
    g, *_ = jnp.linalg.lstsq(d_theta, J[1:] - J[0])
    return g


def make_fd(env: Env, policy: Policy, config: PGConfig = PGConfig(algo="fd")) -> Algorithm:
    check_pg_config(config)
    K, H = config.rollouts, config.T_max
    opt, init = make_optimizer(config.optimizer), pg_init(config)

    def propose(state: PGState, key, hp: PGHParams) -> Proposal:
        """``theta`` (candidate 0) and ``theta + dtheta_k``, all flown with one key."""
        theta = state.theta
        k_dir, k_env = jax.random.split(key)
        d_theta = per_parameter(hp.sigma, theta) * jax.random.normal(
            k_dir, (K,) + theta.shape, theta.dtype)
        offsets = jnp.concatenate([jnp.zeros_like(theta)[None], d_theta])
        return Proposal(offsets, theta + offsets, k_env)

    def refit(state: PGState, plan: Plan, aux, got, hp: PGHParams):
        # a NaN anywhere poisons the regression: skip the step (counted in nonfinite_rollouts)
        g = jnp.where(jnp.all(got.good), fd_gradient(plan.eps[1:, 0], got.ret), 0.0)
        return finish(opt, state, g, hp, got.ret, got.good, dict(fd_return=got.ret[0]), K + 1,
                      jnp.sum(got.steps))

    return make_black_box(env, policy, config, H, init, propose, refit)


FD = register_method(Method(
    name="fd", scenarios="candidates",
    config_type=PGConfig, hparams_type=PGHParams, options=pg_options(0.01),
    build=lambda v, ctx: build_pg(v, ctx, "fd"), make=make_fd,
    steps=lambda c: (c.rollouts + 1) * c.T_max,
    doc="finite-difference gradients, K perturbations by least squares (thesis eqs 1.15-1.16)"))
