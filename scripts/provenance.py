"""What the reproduction scripts stamp on their results: the commit and the machine."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]


def git_commit() -> str:
    """The short hash of the checkout's HEAD ('' outside git)."""
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()


def machine() -> str:
    """``x86_64, jax 0.10.2, cpu``."""
    return f"{platform.machine()}, jax {jax.__version__}, {jax.default_backend()}"
