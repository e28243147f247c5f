"""Ctrl-C and ``kill``: finish the step in hand, keep the work, say how to resume.

Inside :func:`handled`, SIGINT and SIGTERM only set a flag; the training loop reads it
between dispatches (:func:`requested`), saves a checkpoint and raises :class:`Interrupted`
(:func:`check`), which
the command line turns into one line and exit code 130 (SIGINT) or 143 (SIGTERM). A second
signal while the first is being handled ends the process at once, with the same code.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_requested: list[int] = []


class Interrupted(Exception):
    """A signal asked the command to stop; ``signum`` names it, ``detail`` says what was kept
    and how to go on."""

    def __init__(self, signum: int, detail: str = "the work so far is kept"):
        super().__init__(f"{signal.Signals(signum).name}: {detail}")
        self.signum, self.detail = signum, detail

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _handler(signum, frame):
    if _requested:                      # the second: stop now
        sys.stderr.write(f"mcem-jax: {signal.Signals(signum).name} again: stopping now\n")
        sys.stderr.flush()
        os._exit(128 + signum)
    _requested.append(signum)


@contextlib.contextmanager
def handled():
    """SIGINT and SIGTERM as a request to stop (see the module docstring); a no-op outside
    the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _handler) for s in SIGNALS}
    _requested.clear()
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _requested.clear()


def requested() -> int | None:
    return _requested[0] if _requested else None


_ANY = object()


def check(seen=_ANY) -> None:
    """Raise :class:`Interrupted` if a signal asked to stop. ``seen``: what :func:`requested`
    read before the work was kept for it (a signal number or ``None``); only that is raised,
    so a signal arriving after the read, with nothing kept for it yet, waits for the next
    read instead."""
    if seen is _ANY:
        seen = requested()
    if seen is not None:
        raise Interrupted(seen)
