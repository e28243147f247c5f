"""Files the commands write: whole or not at all, into folders never overwritten unasked.

* :func:`atomic` writes through a temporary file in the same folder and ``os.replace`` puts it
  in place, so a reader (or a kill) sees the old file or the new one, never half of one; the
  file gets the mode ``open`` would give it (``666`` less the umask: ``644`` under ``022``), so
  a team can read each other's results;
* :func:`output_folder` makes a command's ``--out`` folder: an existing non-empty folder is an
  error unless the user passed ``--overwrite`` (or the command resumes into it, as ``sweep``
  does); a default name is made unique by exclusive creation, so two runs started in the same
  second get two folders; :func:`forget_created` removes a folder this process created for a
  command that failed, with the files the command wrote there.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from pathlib import Path

class OutputError(ValueError):
    """An output folder that cannot be used (the message says why and what to do)."""


@contextlib.contextmanager
def atomic(path: str | Path, mode: str = "w", **open_kwargs):
    """``with atomic(path) as f: ...`` writes ``path`` whole or not at all."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())     # mkstemp's 600: the mode open() would give
        with os.fdopen(fd, mode, **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        if path.parent in _CREATED:
            _WRITTEN.append(path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    """The process's umask (read by setting it, then putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def printable(text: str) -> str:
    """``text`` with a file name's undecodable bytes (surrogate escapes) as U+FFFD, so it can
    be drawn, stored as UTF-8 or printed."""
    return text.encode("utf-8", "replace").decode("utf-8", "replace")


def write_text(path: str | Path, text: str) -> None:
    with atomic(path, "w", encoding="utf-8") as f:
        f.write(text)


_CREATED: list[Path] = []      # folders this process made
_WRITTEN: list[Path] = []      # files it wrote into them


def output_folder(out: str | None, default: str, *, overwrite: bool = False,
                  resume: bool = False, what: str = "--out") -> Path:
    """The folder a command writes into (see the module docstring); ``default`` is a stem,
    completed with the time (``runs/<stem>-<YYYYmmdd-HHMMSS>[-N]``) when ``out`` is ``None``."""
    if out is None:
        stem = Path(default)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for n in range(1, 1000):
            folder = stem.parent / (f"{stem.name}-{stamp}" + (f"-{n}" if n > 1 else ""))
            try:
                folder.parent.mkdir(parents=True, exist_ok=True)
                folder.mkdir()                          # exclusive: fails if it exists
            except FileExistsError:
                continue
            except OSError as e:
                raise OutputError(f"cannot create the output folder {folder}: "
                                  f"{e.strerror}") from None
            _CREATED.append(folder)
            return folder
        raise OutputError(f"cannot find a free output folder name for {stem}")
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{what} {folder} is a file, not a folder")
    if folder.is_dir() and any(folder.iterdir()) and not (overwrite or resume):
        raise OutputError(f"{what} {folder} is not empty (an earlier run's files are there): "
                          "name another folder, or pass --overwrite to replace the files this "
                          "command writes")
    existed = folder.is_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"{what} {folder}: a file stands in its path") from None
    except OSError as e:
        raise OutputError(f"{what} {folder}: cannot create it ({e.strerror})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {folder}: not writable")
    if not existed:
        _CREATED.append(folder)
    return folder


def forget_created() -> None:
    """A command failed: remove the folders this process created, with the files it wrote
    into them (a ``config.toml`` of a run that never trained), unless something else is there
    too."""
    while _WRITTEN:
        with contextlib.suppress(OSError):
            _WRITTEN.pop().unlink()
    while _CREATED:
        folder = _CREATED.pop()
        with contextlib.suppress(OSError):
            folder.rmdir()                               # only succeeds when empty


def keep_created() -> None:
    """The command succeeded: its folders stay, whatever they hold."""
    _CREATED.clear()
    _WRITTEN.clear()
