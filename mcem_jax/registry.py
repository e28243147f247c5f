"""Names -> environments, their default policies, and algorithms."""

from __future__ import annotations

from mcem_jax.envs import ENVIRONMENTS, Env
from mcem_jax.policies import Policy, helicopter_blocks, robba_state_feedback, sigmoid_linear

# The policy each environment is learned with (thesis's controllers).
DEFAULT_POLICIES = {
    "synthetic": lambda env: sigmoid_linear(env.obs_size),
    "helicopter": lambda env: helicopter_blocks(channels=False),
    "helicopter_channels": lambda env: helicopter_blocks(channels=True),
    "helicopter_expcost": lambda env: helicopter_blocks(channels=False),
    "robba": lambda env: robba_state_feedback(),
    "robba_mjx": lambda env: robba_state_feedback(),
}


def get_env(name: str) -> Env:
    if name not in ENVIRONMENTS:
        raise KeyError(f"unknown environment {name!r}; known: {sorted(ENVIRONMENTS)}")
    return ENVIRONMENTS[name]


def get_policy(env: Env) -> Policy:
    return DEFAULT_POLICIES[env.name](env)
