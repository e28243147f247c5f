"""The accelerations as small transforms of one EM iteration, composed by :func:`chain` (in
the spirit of optax's ``chain``; docs/design.md, "One driver").

An iteration's :class:`EStep` starts from its rollouts' statistics. Each transform's
``before`` acts on the M-step's pool and weights (reuse adds the buffer, best-rollout
selection sets the weights), the M-step runs (:func:`mcem_jax.methods.em.m_step`), and
each ``after`` acts on its result in chain order (reuse refills its buffer, variance adapts
the exploration, the line search moves along the EM step). A transform that does not apply
is the identity, so the plain EM step is ``chain()``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple


class EStep(NamedTuple):
    """One iteration as the transforms see it (every field a traced value or ``None``)."""

    state: Any             # the method's state before the iteration (theta, buffer, scale)
    hp: Any                # the hyperparameters
    stats: Any             # RolloutStats of this iteration's m rollouts
    horizons: Any          # (m,)
    sigma0: Any            # (d,) hparams.sigma, before the scale
    ls_key: Any            # the line search's key (None: rollouts told, no search here)
    pool: Any              # the M-step's rollouts (this iteration's, plus reuse's buffer)
    pool_h: Any            # their horizons
    valid: Any = None      # (n,) a pool slot holds a rollout (None: all)
    pooled: Any = None     # reuse's record of the pool, for its refill
    scenarios: Any = None  # (K,) the iteration's shared scenario keys (None: none)
    w: Any = None          # (n, K) the M-step's weights
    usable: Any = None     # (n,) finite rollouts of filled slots
    theta_em: Any = None   # the EM step's point
    info: Any = None       # the M-step's flags (negative_reward, no_reward, ...)
    theta: Any = None      # theta_{k+1}
    buffer: Any = None     # the next state's reuse buffer
    scale: Any = None      # the next state's exploration scale
    chol: Any = None       # the next state's covariance factor (covariance = "full")
    anchor: Any = None     # the next state's grid anchor (the weighting's step form)
    rollouts: Any = None   # rollouts used, line search included
    env_steps: Any = None  # their environment steps
    extra: Any = None      # the transforms' metrics by name


def identity(e: EStep) -> EStep:
    return e


class Transform(NamedTuple):
    """``before(EStep) -> EStep`` on the pool and weights, ``after`` on the M-step's result."""

    before: Callable[[EStep], EStep] = identity
    after: Callable[[EStep], EStep] = identity


def chain(*transforms: Transform) -> Transform:
    """The transforms one after the other: every ``before`` in order, every ``after`` in
    order."""
    def run(hook):
        def f(e):
            for t in transforms:
                e = getattr(t, hook)(e)
            return e
        return f
    return Transform(run("before"), run("after"))
