"""Step rules from optax for the gradient methods, with the learning rate as traced data.

``optax.inject_hyperparams`` keeps ``learning_rate`` and ``max_norm`` in the optimiser's state;
:func:`ascend` writes this iteration's values there before each step, so a sweep over learning
rates is a ``vmap`` of one compiled update. The rule is

    g <- clip_by_global_norm(g, max_norm)           (max_norm = inf: no clipping)
    theta <- theta + sgd(lr_k) or adam(lr_k) step,  lr_k = lr * lr_decay^k

optax minimises, so the ascent direction ``g`` is passed as the gradient ``-g``.
"""

from __future__ import annotations

import jax.numpy as jnp
import optax

OPTIMIZERS = ("sgd", "adam")


def make_optimizer(name: str) -> optax.GradientTransformation:
    if name not in OPTIMIZERS:
        raise ValueError(f"algo.optimizer must be one of {OPTIMIZERS}, got {name!r}")
    rule = optax.sgd if name == "sgd" else optax.adam

    def chain(learning_rate, max_norm):
        return optax.chain(optax.clip_by_global_norm(max_norm), rule(learning_rate))

    return optax.inject_hyperparams(chain)(learning_rate=0.1, max_norm=jnp.inf)


def ascend(opt: optax.GradientTransformation, opt_state, theta, direction, lr, max_norm):
    """One ascent step along ``direction``: ``(theta_new, opt_state_new)``."""
    hyper = dict(opt_state.hyperparams, learning_rate=jnp.asarray(lr, theta.dtype),
                 max_norm=jnp.asarray(max_norm, theta.dtype))
    opt_state = opt_state._replace(hyperparams=hyper)
    updates, opt_state = opt.update(-direction, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state
