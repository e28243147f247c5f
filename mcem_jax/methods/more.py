"""MORE, model-based relative entropy stochastic search (Abdolmaleki et al. 2015).

The search distribution is ``N(b, Q)``, ``b`` the state's ``theta`` and ``Q = L L^T``. Each
iteration draws ``K`` candidates ``theta_k = b + L z_k`` (``algo.rollouts``), flies each once
for ``H`` steps, and works in the whitened coordinates ``u = L^{-1} (theta - b)``, where the old
distribution is ``N(0, I)``:

1. a quadratic surrogate of the standardised returns, ``R(u) ~ u^T A u + a^T u + a_0``, by
   ridge least squares; ``A`` is made negative definite (its eigenvalues clipped below 0) and
   ``a``, ``a_0`` refitted to what is left (eq 8 and §2.3 of the paper);
2. the new distribution ``pi ~ pi_old^{eta/(eta+omega)} exp(R(u) / (eta + omega))``, in closed
   form ``F = (eta I - 2 A)^{-1}``, ``mu = F a``, ``Sigma = (eta + omega) F`` (eqs 4-6);
3. ``eta`` and ``omega`` from the dual (eq 7): its stationary point puts ``KL(pi || pi_old) =
   eps`` (``algo.kl_bound``) and ``H(pi) >= beta = kappa (H(pi_old) - H_0) + H_0``
   (``algo.entropy_kappa``, ``algo.entropy_floor``). For a given ``eta`` the entropy bound
   gives ``omega`` in closed form; ``eta`` is found by bisection in ``log eta``, a fixed
   number of steps inside the compiled update.

Then ``b <- b + L mu`` and ``L <- L chol(Sigma)``. The returns are standardised before the
fit, so their scale and offset cancel. Fewer usable candidates than the surrogate's
``1 + d + d(d+1)/2`` coefficients still fit (the ridge term), but poorly: give ``rollouts``
above that.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core.base import (BuildContext, Method, Metrics, Option, Plan, check_range,
                                in_range, param_vector, positive_int, register_method, validated)
from mcem_jax.core.environment import Env
from mcem_jax.core.policies import Policy
from mcem_jax.core.temperature import bisect
from mcem_jax.methods.baselines.black_box import Proposal, make_black_box, per_parameter

BISECTION_STEPS = 40
RIDGE = 1e-6          # on the surrogate's normal equations, relative to the candidates' count


class MOREConfig(NamedTuple):
    algo: str = "more"
    rollouts: int = 50              # K candidates per iteration
    T_max: int = 100                # H: steps per rollout


def check_more_hparams(hp) -> None:
    check_range("algo.sigma", hp.sigma, 0, lo_open=True)
    check_range("algo.kl_bound", hp.kl_bound, 0, lo_open=True)
    check_range("algo.entropy_kappa", hp.entropy_kappa, 0, 1)
    check_range("algo.entropy_floor", hp.entropy_floor)


@validated(check_more_hparams)
class MOREHParams(NamedTuple):
    sigma: Any                      # initial std of the search distribution, per parameter
    env: Any
    kl_bound: Any = 1.0             # eps
    entropy_kappa: Any = 0.99       # kappa: beta = kappa (H_old - H_0) + H_0
    entropy_floor: Any = -75.0      # H_0


class MOREState(NamedTuple):
    theta: jax.Array                # b
    iteration: jax.Array
    chol: jax.Array                 # L (NaN until the first update: then diag(sigma))


def features(u):
    """``[1, u, u_i u_j (i <= j)]`` of ``u`` ``(n, d)``."""
    n, d = u.shape
    i, j = np.triu_indices(d)
    return jnp.concatenate([jnp.ones((n, 1), u.dtype), u, u[:, i] * u[:, j]], 1)


def surrogate(u, y, w):
    """``(A, a)`` of the quadratic ``u^T A u + a^T u + a_0`` fitted to ``y`` with weights ``w``
    (0: left out), ``A`` negative definite."""
    n, d = u.shape
    i, j = np.triu_indices(d)

    def ridge(phi, y):
        g = phi.T @ (w[:, None] * phi)
        lam = RIDGE * jnp.maximum(jnp.sum(w), 1.0) * jnp.eye(g.shape[0], dtype=g.dtype)
        return jnp.linalg.solve(g + lam, phi.T @ (w * y))
    beta = ridge(features(u), y)
    A = jnp.zeros((d, d), u.dtype).at[i, j].set(beta[1 + d:])
    A = 0.5 * (A + A.T)               # u_i u_j's coefficient split over (i, j) and (j, i)
    lam, V = jnp.linalg.eigh(A)
    A = (V * jnp.minimum(lam, -1e-6)) @ V.T
    rest = y - jnp.einsum("ni,ij,nj->n", u, A, u)
    lin = ridge(jnp.concatenate([jnp.ones((n, 1), u.dtype), u], 1), rest)
    return A, lin[1:]


def solve(A, a, bound, beta_u, steps: int = BISECTION_STEPS):
    """``(mu, Sigma, eta, omega, kl)`` of the MORE step in whitened coordinates: old ``N(0, I)``,
    surrogate ``(A, a)``, the KL bound and the entropy bound ``beta_u``."""
    d = a.shape[0]
    lam, V = jnp.linalg.eigh(A)                       # lam < 0
    ar = V.T @ a
    log2pie = jnp.log(2 * jnp.pi * jnp.e)

    def at(log_eta):
        eta = jnp.exp(log_eta)
        g = eta - 2 * lam                             # F's inverse eigenvalues
        logdet_f = -jnp.sum(jnp.log(g))
        need = 2 * beta_u - d * log2pie               # log|Sigma| the entropy bound asks
        omega = jnp.maximum(jnp.exp((need - logdet_f) / d) - eta, 0.0)
        s = eta + omega
        mu2 = jnp.sum(ar * ar / (g * g))
        kl = 0.5 * (s * jnp.sum(1 / g) + mu2 - d - (d * jnp.log(s) + logdet_f))
        return kl, omega

    hi = bisect(lambda x: at(x)[0] > bound, jnp.asarray(-20.0, a.dtype),
                jnp.asarray(20.0, a.dtype), steps)
    kl, omega = at(hi)
    eta = jnp.exp(hi)
    g = eta - 2 * lam
    mu = V @ (ar / g)
    sigma = (V * ((eta + omega) / g)) @ V.T
    return mu, sigma, eta, omega, kl


def make_more(env: Env, policy: Policy, config: MOREConfig = MOREConfig()):
    if config.rollouts < 2 or config.T_max < 1:
        raise ValueError(f"algo.rollouts must be >= 2 and algo.H >= 1, got {config.rollouts}, "
                         f"{config.T_max}")
    K, H = config.rollouts, config.T_max

    def init(theta0) -> MOREState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        d = theta.shape[0]
        return MOREState(theta, jnp.zeros((), jnp.int32), jnp.full((d, d), jnp.nan, theta.dtype))

    def factor(state: MOREState, hp: MOREHParams):
        """``L``: ``diag(algo.sigma)`` before the first update."""
        return jnp.where(jnp.isnan(state.chol), jnp.diag(per_parameter(hp.sigma, state.theta)),
                         state.chol)

    def propose(state: MOREState, key, hp: MOREHParams) -> Proposal:
        k_cand, k_env = jax.random.split(key)
        z = jax.random.normal(k_cand, (K,) + state.theta.shape, state.theta.dtype)
        offsets = z @ factor(state, hp).T
        return Proposal(offsets, state.theta + offsets, jax.random.split(k_env, K))

    def refit(state: MOREState, plan: Plan, aux, got, hp: MOREHParams):
        L, b = factor(state, hp), state.theta
        d = b.shape[0]
        u = jax.scipy.linalg.solve_triangular(L, plan.eps[:, 0].T, lower=True).T   # (K, d)
        good = got.good & jnp.isfinite(got.ret)
        w = good.astype(b.dtype)
        n = jnp.maximum(jnp.sum(w), 1.0)
        mean = jnp.sum(w * got.ret) / n
        sd = jnp.sqrt(jnp.sum(w * (got.ret - mean) ** 2) / n)
        y = jnp.where(good, (got.ret - mean) / jnp.where(sd > 0, sd, 1.0), 0.0)
        A, a = surrogate(jnp.where(good[:, None], u, 0.0), y, w)
        logdet_l = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(L))))
        h_old = 0.5 * d * jnp.log(2 * jnp.pi * jnp.e) + logdet_l
        kappa = jnp.asarray(hp.entropy_kappa, b.dtype)
        beta = kappa * (h_old - hp.entropy_floor) + hp.entropy_floor
        mu, sigma, eta, omega, kl = solve(A, a, jnp.asarray(hp.kl_bound, b.dtype),
                                          beta - logdet_l)
        new_b = b + L @ mu
        new_l = L @ jnp.linalg.cholesky(sigma)
        ok = (jnp.sum(good) >= 2) & (sd > 0) & jnp.all(jnp.isfinite(new_l)) & jnp.all(
            jnp.isfinite(new_b))
        new_b, new_l = jnp.where(ok, new_b, b), jnp.where(ok, new_l, L)
        metrics = Metrics.of_candidates(got, new_b, b, jnp.sqrt(jnp.diagonal(new_l @ new_l.T)),
                                        dict(kl_temperature=eta, kl=kl, entropy_omega=omega,
                                             usable_rollouts=jnp.sum(good)))
        return MOREState(new_b, state.iteration + 1, new_l), metrics

    return make_black_box(env, policy, config, H, init, propose, refit)


def _build(v: dict, ctx: BuildContext):
    config = MOREConfig(rollouts=v["rollouts"], T_max=v["H"])
    hparams = MOREHParams(sigma=param_vector("algo.sigma", v["sigma"], ctx.n_params),
                          env=ctx.env_params, kl_bound=v["kl_bound"],
                          entropy_kappa=v["entropy_kappa"], entropy_floor=v["entropy_floor"])
    return config, hparams


MORE = register_method(Method(
    name="more", scenarios="candidates", config_type=MOREConfig, hparams_type=MOREHParams,
    options={"rollouts": Option("int", 50, "K candidates per iteration",
                                check=positive_int("algo.rollouts", 2)),
             "H": Option("int", 100, "steps per rollout (default: the episode length)",
                         check=positive_int("algo.H"), env_default="episode_length"),
             "sigma": Option("floats", 1.0, "initial std of the search distribution"),
             "exploration": Option("str", "episode", "one draw per rollout (MORE's only form)",
                                   choices=("episode",)),
             "kl_bound": Option("float", 1.0, "KL bound eps of each step (traced)",
                                check=in_range("algo.kl_bound", 0, lo_open=True)),
             "entropy_kappa": Option("float", 0.99, "kappa of the entropy bound (traced)",
                                     check=in_range("algo.entropy_kappa", 0, 1)),
             "entropy_floor": Option("float", -75.0, "H_0 of the entropy bound (traced)")},
    build=_build, make=make_more, steps=lambda c: c.rollouts * c.T_max,
    accepts=("T_max", "gamma", "delta", "truncation"),
    doc="MORE: a quadratic surrogate under KL and entropy bounds (Abdolmaleki et al. 2015)"))
