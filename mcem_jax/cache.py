"""The persistent compilation cache: a second invocation loads its programs instead of
compiling them.

The command line enables it before anything compiles. It lives in ``$MCEM_JAX_CACHE_DIR``, or
``$XDG_CACHE_HOME/mcem-jax/xla`` (default ``~/.cache/mcem-jax/xla``); ``MCEM_JAX_CACHE_DIR=off``
turns it off. Every program is cached, however small or quick to compile (JAX's defaults skip
programs that compile in under a second, which is most CPU programs here). The cache is keyed
by the program, the JAX version and the device, so a stale entry is never used; deleting the
folder is always safe. Library users call :func:`enable_compilation_cache` themselves.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def cache_dir() -> Path | None:
    """Where the cache lives, or ``None`` when ``MCEM_JAX_CACHE_DIR=off``."""
    env = os.environ.get("MCEM_JAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "mcem-jax" / "xla"


def enable_compilation_cache(path: str | Path | None = None) -> Path | None:
    """Cache every compiled program in ``path`` (default :func:`cache_dir`); returns the
    folder, or ``None`` if the cache is off."""
    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
