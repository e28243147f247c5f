"""Test-wide settings: the compilation cache goes to a temporary folder, not ~/.cache."""

import os
import tempfile

os.environ.setdefault("MCEM_JAX_CACHE_DIR", tempfile.mkdtemp(prefix="mcem-jax-test-cache-"))

# An environment defined only in the tests, registered like a built-in one: the protocol tests
# (tests/test_env_protocol.py) run over it too.
from helpers import QUAD_ENV  # noqa: E402

from mcem_jax.envs import register_env  # noqa: E402

register_env(QUAD_ENV)
