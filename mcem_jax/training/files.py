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
import re
import tempfile
import time
from pathlib import Path


class OutputError(ValueError):
    """An output folder that cannot be used (the message says why and what to do)."""


@contextlib.contextmanager
def atomic(path: str | Path, mode: str = "w", **open_kwargs):
    """``with atomic(path) as f: ...`` writes ``path`` whole or not at all. A write that fails
    (a full disk, a read-only folder) is an :class:`OutputError` naming the file, and the file
    it would have replaced is left as it was."""
    path = Path(path)
    try:
        fd, tmp = _temporary(path)
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, mode, **open_kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        if path.parent in _CREATED:
            _WRITTEN.append(path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise OutputError(_cannot(path, e)) from None
        raise


def _temporary(path: Path) -> tuple[int, str]:
    """``(fd, name)`` of a new temporary file beside ``path`` (``.NAME.XXXX.tmp``, which
    :func:`clean_stray` removes), in the mode ``open`` would give (mkstemp's is 600)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
    except OSError:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


def _cannot(path: Path, e: OSError) -> str:
    """The one line of a write that failed; what was written before it stays, except in a
    folder this command created, which a failed command removes unless it holds results
    (:func:`forget_created`)."""
    kept = "" if path.parent in _CREATED else " (the files written before it are kept)"
    return f"cannot write {path}: {e.strerror or e}{kept}"


def atomic_together(contents: list[tuple[Path, bytes | str]]) -> None:
    """Several files written whole, all or none: each to a temporary file first (a failure
    leaves every file as it was), then put in place in the given order; if one cannot be put
    in place, those put before it are put back (from a hard link kept of each old file). A kill
    between two renames leaves the earlier files new and the later ones old, so give first the
    file whose being ahead is harmless. A failure is an :class:`OutputError` naming the file."""
    temps, backups, done = [], {}, []
    unchanged = lambda path, e: OutputError(
        f"cannot write {path}: {e.strerror or e} (none of "
        f"{', '.join(Path(p).name for p, _ in contents)} was changed)")
    try:
        for path, data in contents:
            path = Path(path)
            try:
                fd, tmp = _temporary(path)
                temps.append((tmp, path))
                with os.fdopen(fd, "wb") as f:
                    f.write(data if isinstance(data, bytes) else data.encode("utf-8"))
                    f.flush()
                    os.fsync(f.fileno())
                if path.exists():
                    backups[path] = Path(f"{tmp}.old{TMP_SUFFIX}")
                    os.link(path, backups[path])
            except OSError as e:
                raise unchanged(path, e) from None
        for tmp, path in temps:
            try:
                os.replace(tmp, path)
            except OSError as e:
                for earlier in reversed(done):          # put back what was put in place
                    if earlier in backups:
                        os.replace(backups.pop(earlier), earlier)
                    else:
                        os.unlink(earlier)
                raise unchanged(path, e) from None
            done.append(path)
            if path.parent in _CREATED:
                _WRITTEN.append(path)
    finally:
        for tmp, _ in temps:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        for b in backups.values():
            with contextlib.suppress(OSError):
                os.unlink(b)


TMP_SUFFIX = ".tmp"


def clean_stray(folder: str | Path) -> list[Path]:
    """Remove the temporary files a killed write left in ``folder`` (``.NAME.XXXX.tmp``, as
    :func:`atomic` names them); call it only in a folder this command owns."""
    removed = []
    for p in Path(folder).glob(f".*{TMP_SUFFIX}"):
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


@contextlib.contextmanager
def folder_lock(path: str | Path, log=print, what: str = "another command"):
    """An exclusive lock on ``path`` (``fcntl.flock``) for a command's whole work on its
    folder: a second command on the same folder waits (saying so), then finds the first one's
    work done (a sweep trains no point twice, a session tells no iteration twice)."""
    import fcntl

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "a+")
    except OSError as e:
        what = (f"{path}, the lock of {path.parent}," if path.parent.is_dir() else
                f"the folder {path.parent}")
        raise OutputError(f"cannot use {what}: {e.strerror or e}") from None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"{what} is using {path.parent}; waiting for it to finish")
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _umask() -> int:
    """The process's umask (read by setting it, then putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def safe_name(name) -> str:
    """A file or folder name made from a variant's name or a point's label."""
    return re.sub(r"[^A-Za-z0-9_.=,-]+", "_", str(name)).strip("_") or "_"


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
    if existed and (overwrite or resume):
        clean_stray(folder)                  # a killed command's half-written files
    if not existed:
        _CREATED.append(folder)
    return folder


# what a failed command never removes: its results so far (a run's checkpoints and finished
# variants' metrics, a sweep's store, a session's state)
VALUABLE = ("metrics.csv", "checkpoints", "sweep.sqlite", "state.npz", "points.csv")


def forget_created() -> None:
    """A command failed: remove the folders this process created, with the files it wrote
    into them (a ``config.toml`` of a run that never trained), unless something else is there
    too or the folder holds results (:data:`VALUABLE`), which are kept with the folder."""
    valuable = {folder for folder in _CREATED if any((folder / n).exists() for n in VALUABLE)}
    while _WRITTEN:
        path = _WRITTEN.pop()
        if path.parent not in valuable:
            with contextlib.suppress(OSError):
                path.unlink()
    while _CREATED:
        folder = _CREATED.pop()
        if folder not in valuable:
            clean_stray(folder)
            with contextlib.suppress(OSError):
                folder.rmdir()                           # only succeeds when empty


def keep_created() -> None:
    """The command succeeded: its folders stay, whatever they hold."""
    _CREATED.clear()
    _WRITTEN.clear()
