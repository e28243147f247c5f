"""Two caches, so that a second invocation loads its programs instead of compiling them.

- **The compilation cache** (JAX's persistent one): every XLA program, however small or quick
  to compile (JAX's defaults skip programs that compile in under a second, which is most CPU
  programs here). It skips XLA's compile, not the tracing and lowering before it.
- **The program cache**: the training loop's compiled program itself (the one program a run's
  iterations and evaluations run, ``mcem_jax/training/loop.py``), serialised with
  ``jax.experimental.serialize_executable``, so that a second run of the same config traces,
  lowers and compiles nothing. Its key is everything that decides the program: the run's
  whole resolved config (so any change of the config, a traced value too, is a new entry), the
  contents of files the config names, the arguments' shapes and shardings, every file of the
  installed engine (:func:`source_digest`), the versions of the packages traced into it, JAX's
  configuration, ``XLA_FLAGS``, the devices and the host's CPU model and flags. It keeps only
  runs whose environment, policy and method are the engine's own (a user's module may change
  under its name), nothing in a multi-process run, no program loaded from the compilation cache
  (it does not serialise whole) and none with a custom call other than XLA's own (LAPACK's,
  e.g. CMA-ES's ``eigh``, is called through an address of the compiling process: loaded by
  another, it crashed). An entry that cannot be read is a miss. A key's file names an
  executable kept under its lowering's digest, so that a miss whose program lowers as a kept
  one's (a variant that differs only in traced values) loads that one instead of compiling,
  and its next run skips the tracing too.

The command line enables both before anything compiles. They live in
``$MCEM_JAX_CACHE_DIR`` (the program cache in its ``programs`` folder), or
``$XDG_CACHE_HOME/mcem-jax/xla`` (default ``~/.cache/mcem-jax/xla``);
``MCEM_JAX_CACHE_DIR=off`` turns both off. Nothing evicts entries (about a megabyte a
program); deleting the folder is always safe. An entry is a pickle, read only from the
user's own cache folder. Library users call :func:`enable_compilation_cache` and
:func:`enable_program_cache` themselves.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import platform
import re
from pathlib import Path

import jax
from jax.experimental import serialize_executable

from mcem_jax.training.run import identity, static_key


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


# ---- the training loop's programs, compiled and kept ----------------------------------------
# The compilation cache above skips XLA's compile, not the tracing and lowering before it (most
# of a warm first iteration). A program cache entry is the compiled executable itself
# (``jax.experimental.serialize_executable``), keyed on everything that decides it, so a second
# run loads it without tracing, lowering or compiling anything.

_programs: Path | None = None


def enable_program_cache(path: str | Path | None = None) -> Path | None:
    """Keep the training loop's compiled programs in ``path`` (default ``cache_dir() /
    "programs"``); returns the folder, or ``None`` if the cache is off."""
    global _programs
    if path is not None:
        folder = Path(path).expanduser()
    else:
        base = cache_dir()
        folder = None if base is None else base / "programs"
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    _programs = folder
    return folder


def enable_caches() -> Path | None:
    """Both caches, as every command turns them on: the compilation cache in
    :func:`cache_dir`, the program cache in its ``programs`` folder. Returns the folder, or
    ``None`` when ``MCEM_JAX_CACHE_DIR=off``."""
    folder = enable_compilation_cache()
    enable_program_cache()  # off, it also turns off a program cache enabled before
    return folder


def disable_program_cache() -> None:
    global _programs
    _programs = None


# what else decides a compiled program: the packages whose code is traced into it
_TRACED_PACKAGES = ("jax", "jaxlib", "numpy", "brax", "mujoco", "mujoco-mjx", "optax", "evosax",
                    "flax")


@functools.cache
def source_digest() -> str:
    """A digest of every file of the installed engine (``mcem_jax``, its environments
    included) and the versions of the packages traced into its programs."""
    root = Path(__file__).resolve().parents[1]                   # the mcem_jax package
    paths = []
    for folder, dirs, files in os.walk(root, followlinks=True):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        paths += [Path(folder) / f for f in files if not f.endswith((".pyc", ".pyo"))]
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    for pkg in _TRACED_PACKAGES:
        try:
            h.update(f"{pkg}={importlib.metadata.version(pkg)};".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{pkg}=-;".encode())
    return h.hexdigest()


@functools.cache
def _host() -> str:
    """The CPU a program was compiled for (XLA:CPU uses its instruction set): machine, model
    and feature flags, so that a cache shared between machines never loads a foreign one."""
    text = ""
    with contextlib.suppress(OSError):
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        text = "\n".join(dict.fromkeys(ln for ln in lines
                                       if ln.split(":")[0].strip() in ("model name", "flags")))
    return f"{platform.machine()} {platform.processor()} {text}"


def _context() -> dict:
    """What decides a compiled program beside its caller's settings or its lowering:
    :func:`source_digest`, JAX's configuration, ``XLA_FLAGS``, the devices and the host's CPU."""
    config = {k: v for k, v in jax.config.values.items()
              if isinstance(v, (bool, int, float, str, type(None)))}
    backend = jax.devices()[0].client
    return dict(source=source_digest(), jax_config=config,
                xla_flags=os.environ.get("XLA_FLAGS", ""), host=_host(),
                platform=(backend.platform, backend.platform_version),
                devices=[(d.platform, d.device_kind, d.id) for d in jax.devices()])


def _digest(what: dict) -> str:
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:32]


def program_path(parts: dict) -> Path | None:
    """Where the key of the program that ``parts`` (a JSON-able description of everything
    static: the caller's settings, the arguments' tree, shapes, dtypes and shardings)
    describes is kept, or ``None`` when the program cache is off. The key adds
    :func:`_context`. The key's file names the executable (:func:`compile_and_keep`)."""
    if _programs is None or jax.process_count() > 1:      # one process's executables only
        return None
    return _programs / (_digest(dict(parts, **_context())) + ".program")


def executable_path(folder: Path, lowered) -> Path:
    """Where the executable of ``lowered`` (a ``jax.stages.Lowered``) is kept in ``folder``:
    named by its StableHLO text and :func:`_context`, so that keys whose programs lower alike
    (a config's variants that differ only in traced values) share one executable."""
    return folder / (_digest(dict(_context(), hlo=lowered.as_text())) + ".executable")


def describe_args(args) -> list:
    """``args``' tree and every leaf's ``(shape, dtype, sharding)``: the part of a program's
    key its arguments decide."""
    leaves, tree = jax.tree.flatten(args)
    return [str(tree)] + [(tuple(x.shape), str(x.dtype), str(getattr(x, "sharding", None)))
                          for x in leaves]


_hits = [0]


def _count_hit(event: str, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _hits[0] += 1


jax.monitoring.register_event_listener(_count_hit)


def load_program(path: Path):
    """The compiled program kept at ``path`` (a key naming an executable of its folder, or an
    executable), loaded onto the devices, or ``None`` when there is none or it cannot be read
    (a miss: the caller compiles and keeps it anew)."""
    try:
        if path.suffix == ".program":
            name = path.read_text(encoding="ascii").strip()
            if not re.fullmatch(r"[0-9a-f]{32}\.executable", name):
                return None
            path = path.with_name(name)
        with open(path, "rb") as f:
            payload, in_tree, out_tree = pickle.load(f)
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:
        return None


# custom calls whose kernels a serialised executable carries: XLA's own. Any other (LAPACK's
# FFI handlers, e.g. CMA-ES's eigh) is called through an address of this process, and a program
# loaded by another process crashed (a segfault) on it, so such programs are not kept
KEPT_CUSTOM_CALLS = frozenset({"TopK"})


def custom_calls(compiled) -> set[str]:
    """The custom-call targets of a compiled program (its optimised HLO)."""
    return set(re.findall(r'custom_call_target="([^"]+)"', compiled.as_text()))


def save_program(path: Path, compiled) -> bool:
    """Keep ``compiled`` (a ``jax.stages.Compiled``) at ``path``, whole or not at all;
    ``False`` when it has a custom call outside :data:`KEPT_CUSTOM_CALLS` or cannot be
    serialised or written (the cache is then no cache)."""
    from mcem_jax.training.files import atomic

    try:
        if not custom_calls(compiled) <= KEPT_CUSTOM_CALLS:
            return False
        blob = pickle.dumps(serialize_executable.serialize(compiled))
        with atomic(path, "wb") as f:            # a failed write is an OutputError
            f.write(blob)
    except Exception:
        return False
    return True


def _link(path: Path, executable: Path) -> None:
    """The key at ``path`` names ``executable`` (written whole; a failed write keeps none)."""
    from mcem_jax.training.files import atomic

    with contextlib.suppress(Exception):
        with atomic(path, "w") as f:
            f.write(executable.name + "\n")


def compile_and_keep(path: Path | None, lowered):
    """``lowered`` compiled, or loaded when an executable of the same lowering is kept
    (:func:`executable_path`); the key at ``path`` (unless ``None``) then names it. A program
    is kept only when this process compiled it: an executable loaded from the compilation
    cache does not serialise whole (XLA:CPU's kernels are missing from its copy, and running
    one loaded back failed), so a compile that was a compilation-cache hit keeps nothing."""
    if path is None:
        return lowered.compile()
    executable = executable_path(path.parent, lowered)
    compiled = load_program(executable)
    if compiled is not None:
        _link(path, executable)
        return compiled
    hits = _hits[0]
    compiled = lowered.compile()
    if _hits[0] == hits and save_program(executable, compiled):
        _link(path, executable)
    return compiled


def built_in(run) -> bool:
    """Whether every piece of ``run`` (environment, policy, method) is the engine's own, so
    that :func:`mcem_jax.training.cache.source_digest` covers its code (the program cache keeps only
    those programs: a user's module may change under the same name)."""
    pieces = [getattr(run.env, f.name) for f in dataclasses.fields(run.env)]
    pieces += [run.policy.apply, run.method.make, run.method.build]
    for f in pieces:
        f = getattr(f, "func", f)                        # functools.partial
        if callable(f) and not getattr(f, "__module__", "").startswith("mcem_jax"):
            return False
    return True


def program_parts(runs: list, K: int, args) -> dict:
    """What decides the training loop's program beside the engine's code: the runs' static
    settings and whole resolved configs (the first run's; a batch's runs share the rest), the
    contents of files the config names, the runs' count, ``K`` and the arguments."""
    run = runs[0]
    named = sorted({v for v in jax.tree.leaves(run.resolved)         # a dict's strings too
                    if isinstance(v, str) and len(v) < 4096 and Path(v).is_file()})
    return dict(program="train", static=repr(static_key(run)), resolved=identity(run.resolved),
                files={p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in named},
                runs=len(runs), K=K, args=describe_args(args))
