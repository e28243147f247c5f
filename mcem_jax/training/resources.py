"""What a run needs, checked before its long part starts.

* **Memory**: XLA's analysis of the compiled update (arguments + outputs + temporaries, per
  device) against what the device has (a GPU's allocator limit; on CPU the host's available
  memory, inside a cgroup's limit when there is one, shared by every CPU device). A program
  that does not fit is a :class:`ResourceError` naming the static sizes to lower, before it
  runs. ``MCEM_JAX_MEMORY`` (bytes, or e.g. ``"8G"``) sets the budget by hand.
* **Time**: when an iteration takes many environment steps, a short probe times the
  environment's own step here and :func:`estimate` says how long an iteration will take; a
  :class:`Heartbeat` prints a line every few seconds while the first iteration compiles and
  runs, so a long wait is never silent.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# an iteration of at least this many environment steps gets a timing probe and, when the
# estimate is long, a notice; below it a probe would cost more than it tells
PROBE_STEPS = 20_000_000
LONG_SECONDS = 10.0


class ResourceError(RuntimeError):
    """A program that does not fit this machine (the message says what to lower)."""


def _bytes(text: str) -> int:
    units = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    unit = t[-1:] if t[-1:] in units else ""
    try:
        value = float(t[: len(t) - len(unit)])
    except ValueError:
        raise ResourceError(f"MCEM_JAX_MEMORY must be a number of bytes such as 8G, "
                            f"got {text!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise ResourceError(f"MCEM_JAX_MEMORY must be a positive number of bytes, got {text!r}")
    return int(value * units[unit])


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text()
    except OSError:
        return None


def host_available() -> int | None:
    """Bytes the host can still give this process: ``MemAvailable``, capped by a cgroup v2
    limit less its usage; ``None`` when neither can be read."""
    found = []
    meminfo = _read("/proc/meminfo")
    for line in (meminfo or "").splitlines():
        if line.startswith("MemAvailable:"):
            found.append(int(line.split()[1]) * 1024)
    limit, used = _read("/sys/fs/cgroup/memory.max"), _read("/sys/fs/cgroup/memory.current")
    if limit and used and limit.strip() != "max":
        found.append(int(limit) - int(used))
    return min(found) if found else None


def host_budget() -> tuple[int | None, str]:
    """``(bytes the host may still give, where the number came from)``."""
    if os.environ.get("MCEM_JAX_MEMORY"):
        return _bytes(os.environ["MCEM_JAX_MEMORY"]), "MCEM_JAX_MEMORY"
    return host_available(), "the host's available memory"


def budget(devices) -> tuple[int | None, str]:
    """``(bytes one device's program may use, where the number came from)``."""
    d = devices[0]
    if not os.environ.get("MCEM_JAX_MEMORY") and d.platform != "cpu":
        stats = d.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"{d.platform}"
    have, source = host_budget()
    # CPU devices (jax_num_cpu_devices) share the host's memory
    return (None if have is None else have // len(devices)), source


def needed(compiled) -> int | None:
    """Bytes a device needs to run ``compiled`` (XLA's memory analysis), ``None`` if unknown."""
    try:
        m = compiled.memory_analysis()
    except Exception:       # noqa: BLE001 - a backend without the analysis: nothing to check
        return None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - m.alias_size_in_bytes)


def size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000
    raise AssertionError


def check_memory(compiled, devices, what: str, lower) -> None:
    """Raise :class:`ResourceError` when ``compiled`` needs more memory per device than the
    budget; ``what`` names the program, ``lower`` (text, or :class:`Sizes`) the settings that
    shrink it."""
    need = needed(compiled)
    have, source = budget(devices)
    if need is None or have is None or need <= 0.9 * have:
        return
    n = len(devices)
    on = f" on each of {n} devices" if n > 1 else ""
    raise ResourceError(f"{what} needs about {size(need)} of memory{on} (XLA's memory "
                        f"analysis), more than the {size(have)} available ({source}): lower "
                        f"{_lower(lower)}")


def _avals(jaxpr):
    """Every value's abstract value in ``jaxpr`` and the jaxprs inside it (scan, while, cond)."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    for v in jaxpr.invars:
        yield v.aval
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            yield v.aval
        for param in eqn.params.values():
            for sub in (param if isinstance(param, (tuple, list)) else (param,)):
                if hasattr(sub, "eqns") or hasattr(getattr(sub, "jaxpr", None), "eqns"):
                    yield from _avals(sub)


def check_host(nbytes: int, what: str, lower) -> None:
    """Refuse ``nbytes`` of host arrays (built before anything compiles) beyond the budget."""
    have, source = host_budget()
    if have is not None and nbytes > 0.9 * have:
        raise ResourceError(f"{what} needs {size(nbytes)} on the host, more than the "
                            f"{size(have)} available ({source}): lower {_lower(lower)}")


def check_arrays(traced, devices, what: str, lower) -> None:
    """Before XLA sees ``traced`` (``jax.jit(f).trace(...)``): refuse one whose arrays are too
    large to build at all (an element count past 2^62 makes XLA abort the process) or whose
    largest array alone exceeds the memory budget."""
    largest, shape, dtype = 0, (), None
    for aval in _avals(traced.jaxpr):
        dims = getattr(aval, "shape", None)
        if dims is None:
            continue
        n = math.prod(int(x) for x in dims)
        if n > largest:
            largest, shape, dtype = n, tuple(dims), aval.dtype
    if largest == 0:
        return
    try:
        itemsize = np.dtype(dtype).itemsize
    except TypeError:                     # a key type: its data are a few uint32 words
        itemsize = 16
    nbytes = largest * itemsize
    if largest >= 2 ** 62:
        raise ResourceError(f"{what} would build an array of shape {shape}, too large for any "
                            f"machine: lower {_lower(lower, shape)}")
    have, source = budget(list(devices))
    if have is not None and nbytes > 0.9 * have * len(devices):
        raise ResourceError(f"{what} would build an array of shape {shape} ({size(nbytes)}), "
                            f"more than the {size(have * len(devices))} available ({source}): "
                            f"lower {_lower(lower, shape)}")


def lower_checked(jitted, args, what: str, lower, devices=None):
    """``jitted`` traced and lowered for ``args``, refused by :func:`check_arrays` when its
    arrays do not fit (``devices``: where it runs; default the first device)."""
    traced = jitted.trace(*args)
    check_arrays(traced, list(devices or jax.devices()[:1]), what, lower)
    return traced.lower()


def compile_checked(jitted, args, what: str, lower, devices=None):
    """``jitted`` traced, lowered and compiled for ``args``, refused by :func:`check_arrays`
    and :func:`check_memory` when it does not fit (``devices``: where it runs; default the
    first device)."""
    compiled = lower_checked(jitted, args, what, lower, devices).compile()
    check_memory(compiled, list(devices or jax.devices()[:1]), what, lower)
    return compiled


class Sizes:
    """The static sizes of a run, to name in a message what to lower: the integer fields of
    a method's config (``algo.<field>``) and ``train.seeds``.

    ``text(shape)`` names the sizes that are dimensions of ``shape`` (the array too large);
    without a shape, or when none is, those that ``steps(config)`` (the method's environment
    steps per update) grows with, largest first, else the two largest. ``extra`` is added."""

    def __init__(self, config, seeds: int, steps=None, extra: str = ""):
        fields = getattr(config, "_fields", ())
        self.ints = [(getattr(config, f), f"algo.{f}") for f in fields
                     if isinstance(getattr(config, f), int)
                     and not isinstance(getattr(config, f), bool)]
        self.growing = self.ints
        if steps is not None:
            base = steps(config)
            self.growing = [(v, n) for v, n in self.ints
                            if v > 0 and steps(config._replace(**{n[5:]: 2 * v})) > base]
        self.seeds, self.extra = seeds, extra

    def text(self, shape=None) -> str:
        dims = set(shape or ())
        named = [(v, n) for v, n in self.ints + [(self.seeds, "train.seeds")]
                 if v > 1 and v in dims]
        if not named:
            named = sorted(self.growing, reverse=True)[:3] + [(self.seeds, "train.seeds")]
        shown = [f"{n} ({v})" for v, n in sorted(named, reverse=True)
                 if v > 1 or n == "train.seeds"]
        return ", ".join(shown) + self.extra

    def __str__(self) -> str:
        return self.text()


def _lower(lower, shape=None) -> str:
    return lower.text(shape) if isinstance(lower, Sizes) else str(lower)


def steps_per_second(env, policy, theta, env_params, batch: int, steps: int = 32) -> float:
    """Environment steps per second of ``batch`` deterministic rollouts here (compiled once,
    median of three timed calls): a probe for :func:`estimate`."""
    from mcem_jax.core.rollout import evaluate

    batch = int(max(1, min(batch, 1024)))
    f = jax.jit(lambda th, k, p: evaluate(env, policy, th, k, p, n=batch, T=steps)[0])
    args = (jnp.asarray(theta), jax.random.key(0), env_params)
    f(*args).block_until_ready()
    times = []
    for _ in range(3):
        t = time.perf_counter()
        f(*args).block_until_ready()
        times.append(time.perf_counter() - t)
    return batch * steps / max(float(np.median(times)), 1e-9)


def estimate(env_steps: int, rate: float) -> float:
    """Seconds for ``env_steps`` environment steps at ``rate`` steps/s (a lower bound: the
    update's own algebra comes on top)."""
    return env_steps / rate


def time_notice(env, policy, theta, env_params, *, steps: int, batch: int, label: str,
                what: str, lower: str, repeats: int = 1, parallel: int = 1, write=None,
                quiet: bool = False) -> str:
    """When ``steps`` environment steps (one ``what``, done ``repeats`` times) are many, probe
    the environment's speed here and, if it adds up to :data:`LONG_SECONDS` or more, write one
    line with the estimate and what to ``lower``; returns the estimate as a suffix for
    :class:`Heartbeat` lines (``""`` when short). ``quiet`` (``--quiet``) writes it only when
    the whole adds up to :data:`QUIET_SECONDS` (an hour) or more: quiet never hides that."""
    if steps < PROBE_STEPS:
        return ""
    rate = steps_per_second(env, policy, theta, env_params, batch=batch) * parallel
    seconds = estimate(steps, rate)
    if seconds < LONG_SECONDS or (quiet and seconds * repeats < QUIET_SECONDS):
        return ""
    total = f" and {duration(seconds * repeats)} in all" if repeats > 1 else ""
    (write or (lambda line: print(line, file=sys.stderr, flush=True)))(
        f"{label} {what} takes up to {steps:.3g} environment steps; at the {rate:.3g} steps/s "
        f"a probe of environment '{env.name}' ran here, that is at least {duration(seconds)}"
        f"{total}. To go faster, lower {lower}")
    return f" (estimated at least {duration(seconds)})"


QUIET_SECONDS = 3600.0


def duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.0f} days"


class ProgressLines:
    """Progress off a terminal (where no bar is drawn): ``update(done, value)`` writes
    ``label iteration done/total (P%), eval_return v; T so far, about R left`` at most once
    every ``every`` seconds, and for the last iteration once one was written; the time left
    is the mean time of an iteration so far times those left; a run shorter than ``every``
    writes nothing.
    ``enabled=False`` writes nothing."""

    def __init__(self, label: str, total: int, every: float, enabled: bool = True,
                 write=None, clock=time.perf_counter):
        self.label, self.total, self.every, self.enabled = label, total, every, enabled
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self.clock = clock
        self._t0 = self._last = clock()
        self._shown = False

    def update(self, done: int, value: float) -> None:
        now = self.clock()
        if not self.enabled or (now - self._last < self.every
                                and (done < self.total or not self._shown)):
            return
        self._last, self._shown = now, True
        elapsed = now - self._t0
        left = elapsed / max(done, 1) * (self.total - done)
        pct = 100.0 * done / max(self.total, 1)
        self.write(f"{self.label} iteration {done}/{self.total} ({pct:.0f}%), eval_return "
                   f"{value:.4g}; {duration(elapsed)} so far, "
                   + ("done" if done >= self.total else f"about {duration(left)} left"))


class Heartbeat:
    """``with Heartbeat(label) as beat: beat.phase("compiling"); ...``: once a phase has lasted
    ``after`` seconds, write ``label: <phase>, N s so far`` every ``every`` seconds until the
    next phase or the end of the block (a daemon thread; ``enabled=False`` writes nothing).
    Short phases, such as the iterations of an ordinary run, write nothing."""

    def __init__(self, label: str, enabled: bool = True, after: float = 10.0,
                 every: float = 10.0, write=None, note: str = ""):
        self.label, self.enabled, self.after, self.every = label, enabled, after, every
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self.note = note
        self._phase, self._since = "starting", time.perf_counter()
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def phase(self, name: str) -> None:
        with self._lock:
            self._phase, self._since = name, time.perf_counter()

    def _beat(self):
        shown = None
        while not self._done.wait(min(self.after, self.every, 1.0)):
            with self._lock:
                phase, since = self._phase, self._since
            elapsed = time.perf_counter() - since
            if elapsed < self.after:
                continue
            if shown is not None and shown[0] == (phase, since) and elapsed - shown[1] < self.every:
                continue
            shown = ((phase, since), elapsed)
            self.write(f"{self.label}: {phase}, {duration(elapsed)} so far{self.note}")

    def __enter__(self):
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        if self._thread.is_alive():
            self._thread.join()
        return False
