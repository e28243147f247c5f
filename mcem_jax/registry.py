"""Names -> environments, their default policies, and algorithms."""

from __future__ import annotations

from mcem_jax.envs import ENVIRONMENTS, Env
from mcem_jax.policies import Policy, sigmoid_linear

# The policy each environment is learned with (thesis's controllers).
DEFAULT_POLICIES = {
    "synthetic": lambda env: sigmoid_linear(env.obs_size),
}


def get_env(name: str) -> Env:
    if name not in ENVIRONMENTS:
        raise KeyError(f"unknown environment {name!r}; known: {sorted(ENVIRONMENTS)}")
    return ENVIRONMENTS[name]


def get_policy(env: Env) -> Policy:
    return DEFAULT_POLICIES[env.name](env)
