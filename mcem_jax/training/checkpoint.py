"""Checkpoints of training in progress, so that a killed or interrupted run resumes.

``mcem-jax run`` keeps them in ``OUT/checkpoints/`` (a sweep in its own ``OUT/checkpoints/``):

``NAME.done.npz``        a finished variant's result (:func:`mcem_jax.training.loop.train`'s arrays);
``NAME.it-000123.npz``   training in progress after 123 iterations: every leaf of every seed's
                         method state by name (as a session's ``state.npz``), the metrics of
                         iterations 0..122, and ``meta`` (JSON: the format, the iteration and
                         the fingerprint of the runs it belongs to).

Each file is written whole (:func:`mcem_jax.training.files.atomic`): a kill leaves the last complete
checkpoint. The last two of a name are kept; a latest one that cannot be read falls back to the
one before. A resumed run takes the same iterations' keys (``fold_in(seed_key, k)``) through
the same compiled program, so it ends with the numbers, bit for bit, of a run never killed.

The format is NumPy's ``.npz``, the one a session's state already has: the checkpoints are
small host arrays, and an ``.npz`` reads back with NumPy alone.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.training.files import OutputError, atomic, clean_stray, safe_name
from mcem_jax.training.run import identity, plain

FORMAT = 1
KEEP = 2


def fingerprint(runs) -> str:
    """What a checkpoint belongs to: the runs' names and resolved configs (all but the keys
    that change no number), with the package version."""
    from mcem_jax._version import __version__

    text = json.dumps([{"name": r.name, **plain(identity(r.resolved))} for r in runs],
                      sort_keys=True, default=str)
    return hashlib.sha256(f"{__version__}:{text}".encode()).hexdigest()[:24]


def _is_key(leaf) -> bool:
    return jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def named_leaves(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Every leaf of ``tree`` by its path (``prefix + "buffer/num"``), typed keys as their key
    data: how checkpoints and a session's ``state.npz`` store a pytree."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {prefix + jax.tree_util.keystr(path, simple=True, separator="/"):
            np.asarray(jax.random.key_data(leaf) if _is_key(leaf) else leaf)
            for path, leaf in leaves}


def from_named(template, data: dict, prefix: str = "", impl=None, batched: bool = False):
    """The tree of ``template``'s structure from :func:`named_leaves`' arrays, each leaf of the
    template's dtype (keys wrapped with ``impl``) and shape (``batched``: after the first axis,
    whose length may differ); a ``ValueError`` names a missing or misshapen leaf."""
    leaves = []
    for p, leaf in jax.tree_util.tree_flatten_with_path(template)[0]:
        name = prefix + jax.tree_util.keystr(p, simple=True, separator="/")
        got = data.get(name)
        want = tuple(leaf.shape)[1:] if batched else tuple(leaf.shape)
        if got is None or (not _is_key(leaf) and
                           (got.shape[1:] if batched else got.shape) != want):
            raise ValueError(f"{name} is missing or has another shape")
        leaves.append(jax.random.wrap_key_data(jnp.asarray(got), impl=impl) if _is_key(leaf)
                      else np.asarray(got).astype(leaf.dtype))
    return jax.tree.unflatten(jax.tree.structure(template), leaves)


class Checkpoints:
    """The checkpoints in ``folder``; ``every``: seconds between saves of training in
    progress (:meth:`due`). Opening them removes the temporary file of a write a kill cut
    short: one command at a time owns the folder (a sweep holds its lock)."""

    def __init__(self, folder, every: float = 60.0):
        self.folder, self.every = Path(folder), float(every)
        self.loaded: Path | None = None       # the file load() last read
        if self.folder.exists() and not self.folder.is_dir():
            raise OutputError(f"{self.folder} is a file, where the checkpoints' folder goes: "
                              "move it away (or use another --out)")
        self._last = time.monotonic()
        clean_stray(self.folder)            # a write a kill cut short

    # -- training in progress ----------------------------------------------------------------
    def due(self) -> bool:
        return time.monotonic() - self._last >= self.every

    def _files(self, name: str) -> list[Path]:
        """``name``'s checkpoints, oldest first (a folder under a checkpoint's name is none)."""
        return sorted(p for p in self.folder.glob(f"{safe_name(name)}.it-*.npz") if p.is_file())

    def save(self, name: str, runs, iteration: int, state, rows) -> None:
        """Training of ``runs`` after ``iteration`` iterations: ``state`` (host arrays, the
        members first) and ``rows`` (per iteration, per run, a dict of ``(seeds, ...)``)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        arrays = named_leaves(state, "state/")
        for p in range(len(runs)):
            for key in (rows[0][p] if rows else {}):
                arrays[f"rows/{p}/{key}"] = np.stack([np.asarray(r[p][key]) for r in rows])
        arrays["meta"] = np.asarray(json.dumps(dict(format=FORMAT, iteration=int(iteration),
                                                    fingerprint=fingerprint(runs))))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        with atomic(self.folder / f"{safe_name(name)}.it-{int(iteration):09d}.npz", "wb") as f:
            f.write(buf.getvalue())
        for old in self._files(name)[:-KEEP]:
            old.unlink(missing_ok=True)
        self._last = time.monotonic()

    def load(self, name: str, runs, template):
        """``(iteration, state, rows)`` of the latest readable checkpoint of ``runs`` (``None``
        without one); ``template``: a state of the right structure (its leaves give names,
        shapes after the first axis, and dtypes)."""
        want = fingerprint(runs)
        for path in reversed(self._files(name)):
            try:
                with np.load(path) as z:
                    data = {k: z[k] for k in z.files}
                meta = json.loads(str(data.pop("meta")))
                if meta.get("format") != FORMAT or meta.get("fingerprint") != want:
                    continue
                state = from_named(template, data, "state/", batched=True)
                n = int(meta["iteration"])
                rows = [[{k.split("/", 2)[2]: v[i] for k, v in data.items()
                          if k.startswith(f"rows/{p}/")} for p in range(len(runs))]
                        for i in range(n)]
                theta = np.asarray(getattr(state, "theta", np.zeros(0)), float)
            except Exception:  # noqa: BLE001 - truncated, foreign, short of rows: the one before
                continue
            if not np.all(np.isfinite(theta)):   # training never keeps one: damaged, the one before
                continue
            self.loaded = path
            return n, state, rows
        return None

    def forget(self, name: str) -> None:
        """The training of ``name`` is over (stored or finished): its checkpoints go."""
        for path in self._files(name):
            path.unlink(missing_ok=True)

    # -- finished variants -------------------------------------------------------------------
    def save_result(self, run, result: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        arrays = {k: np.asarray(v) for k, v in result.items()}
        arrays["meta"] = np.asarray(json.dumps(dict(format=FORMAT,
                                                    fingerprint=fingerprint([run]))))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        with atomic(self.folder / f"{safe_name(run.name)}.done.npz", "wb") as f:
            f.write(buf.getvalue())
        self.forget(run.name)

    def result(self, run) -> dict | None:
        """A finished variant's result, or ``None`` (none, another config's, unreadable)."""
        path = self.folder / f"{safe_name(run.name)}.done.npz"
        try:
            with np.load(path) as z:
                data = {k: z[k] for k in z.files}
            meta = json.loads(str(data.pop("meta")))
        except Exception:                # noqa: BLE001 - missing or unreadable: train it again
            return None
        if meta.get("fingerprint") != fingerprint([run]):
            return None
        return {k: (v.item() if v.ndim == 0 else v) for k, v in data.items()}
