"""Episodic REPS (Peters, Muelling & Altun 2010; Deisenroth, Neumann & Peters 2013, §2.4.2.2):
PoWER's update with the episode form of the KL-bounded weighting always on.

Each of ``m`` rollouts of ``H`` steps flies ``theta_k + eps_i`` with one draw ``eps_i`` per
rollout, and earns the return ``R_i``. With ``eta`` the temperature whose weights lie
``kl_bound`` from uniform in KL (:mod:`mcem_jax.core.temperature`),

    p_i = exp(R_i / eta) / sum_j exp(R_j / eta),    theta_{k+1} = theta_k + sum_i p_i eps_i,

the weighted maximum-likelihood mean; ``covariance`` adapts the exploration from the same
weights (``diag``, the default, or ``full``: :mod:`~mcem_jax.methods.accel.covariance`). It is
:func:`mcem_jax.methods.em.make_em` on :class:`~mcem_jax.methods.em.REPSConfig`, so selection,
reuse and the line search compose with it as with PoWER.
"""

from __future__ import annotations

from mcem_jax.core.base import (BuildContext, Method, Option, in_range, positive_int,
                                register_method)
from mcem_jax.methods import em
from mcem_jax.methods.accel.elite import resolve_elite

KEPT = ("rollouts", "sigma", "elite", "elite_frac", "line_search", "ls_rollouts", "ls_max",
        "ls_steps", "reuse", "sigma_band", "rng_block", "rollout_axis", "chunk")


def _options() -> dict[str, Option]:
    shared = em._shared_options()
    return {**{k: shared[k] for k in KEPT},
            "H": Option("int", 100, "steps per rollout (default: the episode length)",
                        check=positive_int("algo.H"), env_default="episode_length"),
            "exploration": Option("str", "episode", "one draw per rollout (REPS's only form)",
                                  choices=("episode",)),
            "kl_bound": Option("float", em.KL_BOUND_DEFAULT, "KL bound eps of the rollouts' "
                               "weights from uniform", check=in_range("algo.kl_bound", 0,
                                                                      lo_open=True)),
            **em._covariance_option("diag")}


def _build(v: dict, ctx: BuildContext):
    config = em.REPSConfig(
        H=v["H"], elite=resolve_elite(v), covariance=v["covariance"],
        **{k: v[k] for k in ("rollouts", "line_search", "ls_rollouts", "ls_max", "ls_steps",
                             "reuse", "rng_block", "rollout_axis", "chunk")})
    return config, em._power_hparams(v, ctx, float(v["kl_bound"]))


REPS = register_method(Method(
    name="reps", scenarios="groups",
    config_type=em.REPSConfig, hparams_type=em.PoWERHParams, options=_options(),
    build=_build, make=em.make_em, accepts=em.MCEM_ONLY, steps=em.update_steps,
    doc="episodic REPS: PoWER's rollouts weighted by exp(R / eta), eta from the KL bound "
        "(Peters et al. 2010); the covariance adapted from the same weights"))
