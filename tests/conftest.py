"""Test-wide settings: the compilation cache goes to a temporary folder, not ~/.cache."""

import os
import tempfile

os.environ.setdefault("MCEM_JAX_CACHE_DIR", tempfile.mkdtemp(prefix="mcem-jax-test-cache-"))
