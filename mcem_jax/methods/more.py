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
fit, so their scale and offset cancel.

The surrogate models ``R(theta)``, which does not depend on the search distribution, so the
paper fits it on a pool of recent samples, not only this iteration's (§2.3): ``algo.pool``
iterations of candidates, each whitened by the current ``L`` and ``b``. ``algo.surrogate``:
``"full"`` (``1 + d + d(d+1)/2`` coefficients) or ``"diag"`` (``A`` diagonal, ``1 + 2d``), for
policies with more parameters than a batch can fit. The defaults (``"auto"``, pool ``0``):
``"full"`` on this iteration's candidates where they outnumber its coefficients, else
``"diag"`` on the fewest iterations whose candidates number at least 1.5 times its
coefficients (:func:`resolve`; docs/design.md, "MORE's surrogate").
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
SURROGATES = ("auto", "full", "diag")
POOL_MARGIN = 1.5     # "auto": a diagonal surrogate's pool holds this many samples a coefficient


class MOREConfig(NamedTuple):
    algo: str = "more"
    rollouts: int = 50              # K candidates per iteration
    T_max: int = 100                # H: steps per rollout
    surrogate: str = "auto"         # "full" | "diag" | "auto" (:func:`resolve`)
    pool: int = 0                   # iterations of candidates the surrogate is fitted on (0: auto)


def coefficients(d: int, surrogate: str) -> int:
    """The quadratic surrogate's coefficients in ``d`` parameters."""
    return 1 + 2 * d if surrogate == "diag" else 1 + d + d * (d + 1) // 2


def resolve(config: MOREConfig, d: int) -> tuple[str, int]:
    """``(surrogate, pool)``: ``"auto"`` is ``"full"`` where ``K`` candidates (times the pool)
    outnumber its coefficients, else ``"diag"``; pool ``0`` is 1 for a full surrogate, and for a
    diagonal one the fewest iterations of ``K`` holding ``POOL_MARGIN`` samples a coefficient."""
    K, pool = config.rollouts, config.pool
    form = config.surrogate
    if form == "auto":
        form = "full" if K * max(pool, 1) >= coefficients(d, "full") else "diag"
    if not pool:
        pool = 1 if form == "full" else max(1, -(-int(POOL_MARGIN * coefficients(d, form)) // K))
    return form, pool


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


class Pool(NamedTuple):
    """The last ``pool`` iterations' candidates, oldest first: ``(P K, d)`` parameters, their
    returns and whether each is usable (false until filled)."""
    theta: jax.Array
    ret: jax.Array
    good: jax.Array


class MOREState(NamedTuple):
    theta: jax.Array                # b
    iteration: jax.Array
    chol: jax.Array                 # L (NaN until the first update: then diag(sigma))
    pool: Pool | None = None        # earlier iterations' candidates (None: pool 1, none kept)


def features(u):
    """``[1, u, u_i u_j (i <= j)]`` of ``u`` ``(n, d)``."""
    n, d = u.shape
    i, j = np.triu_indices(d)
    return jnp.concatenate([jnp.ones((n, 1), u.dtype), u, u[:, i] * u[:, j]], 1)


def surrogate(u, y, w, form: str = "full"):
    """``(A, a)`` of the quadratic ``u^T A u + a^T u + a_0`` fitted to ``y`` with weights ``w``
    (0: left out), ``A`` negative definite; ``form`` ``"diag"``: ``A`` diagonal, the features
    ``[1, u, u_i^2]``."""
    n, d = u.shape
    i, j = np.triu_indices(d)

    def ridge(phi, y):
        g = phi.T @ (w[:, None] * phi)
        lam = RIDGE * jnp.maximum(jnp.sum(w), 1.0) * jnp.eye(g.shape[0], dtype=g.dtype)
        return jnp.linalg.solve(g + lam, phi.T @ (w * y))
    if form == "diag":
        beta = ridge(jnp.concatenate([jnp.ones((n, 1), u.dtype), u, u * u], 1), y)
        A = jnp.diag(jnp.minimum(beta[1 + d:], -1e-6))
    else:
        beta = ridge(features(u), y)
        A = jnp.zeros((d, d), u.dtype).at[i, j].set(beta[1 + d:])
        A = 0.5 * (A + A.T)           # u_i u_j's coefficient split over (i, j) and (j, i)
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
    if config.surrogate not in SURROGATES or config.pool < 0:
        raise ValueError(f"algo.surrogate must be one of {SURROGATES} and algo.pool >= 0, got "
                         f"{config.surrogate!r}, {config.pool}")
    K, H = config.rollouts, config.T_max
    form, P = resolve(config, policy.n_params)

    def init(theta0) -> MOREState:
        theta = jnp.asarray(theta0, jnp.result_type(float))
        d = theta.shape[0]
        pool = None if P == 1 else Pool(jnp.zeros(((P - 1) * K, d), theta.dtype),
                                         jnp.zeros(((P - 1) * K,), theta.dtype),
                                         jnp.zeros(((P - 1) * K,), bool))
        return MOREState(theta, jnp.zeros((), jnp.int32), jnp.full((d, d), jnp.nan, theta.dtype),
                         pool)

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
        offsets, ret = plan.eps[:, 0], got.ret
        good = got.good & jnp.isfinite(got.ret)
        pool = state.pool
        if pool is not None:            # the earlier candidates, whitened by today's L and b
            offsets = jnp.concatenate([pool.theta - b, offsets])
            ret = jnp.concatenate([pool.ret, ret])
            good = jnp.concatenate([pool.good, good])
            pool = Pool(jnp.concatenate([pool.theta, b + plan.eps[:, 0]])[K:],
                        jnp.concatenate([pool.ret, jnp.where(good[-K:], got.ret, 0.0)])[K:],
                        good[K:])
        u = jax.scipy.linalg.solve_triangular(L, offsets.T, lower=True).T          # (P K, d)
        w = good.astype(b.dtype)
        n = jnp.maximum(jnp.sum(w), 1.0)
        ret = jnp.where(good, ret, 0.0)
        mean = jnp.sum(w * ret) / n
        sd = jnp.sqrt(jnp.sum(w * (ret - mean) ** 2) / n)
        y = jnp.where(good, (ret - mean) / jnp.where(sd > 0, sd, 1.0), 0.0)
        A, a = surrogate(jnp.where(good[:, None], u, 0.0), y, w, form)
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
                                             usable_rollouts=jnp.sum(good[-K:])))
        return MOREState(new_b, state.iteration + 1, new_l, pool), metrics

    return make_black_box(env, policy, config, H, init, propose, refit)


def _build(v: dict, ctx: BuildContext):
    config = MOREConfig(rollouts=v["rollouts"], T_max=v["H"], surrogate=v["surrogate"],
                        pool=v["pool"])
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
             "entropy_floor": Option("float", -75.0, "H_0 of the entropy bound (traced)"),
             "surrogate": Option("str", "auto", "the quadratic's form: full, diag, or auto "
                                 "(full where the candidates outnumber its coefficients)",
                                 choices=SURROGATES),
             "pool": Option("int", 0, "iterations of candidates the surrogate is fitted on (0: "
                            "auto, 1 for a full surrogate)", check=positive_int("algo.pool", 0))},
    build=_build, make=make_more, steps=lambda c: c.rollouts * c.T_max,
    accepts=("T_max", "gamma", "delta", "truncation"),
    doc="MORE: a quadratic surrogate under KL and entropy bounds (Abdolmaleki et al. 2015)"))
