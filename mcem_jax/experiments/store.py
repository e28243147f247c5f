"""The sweep store: finished points in SQLite, so an interrupted sweep resumes.

One file, ``sweep.sqlite``. A point is keyed by a fingerprint of everything
that determines its numbers (its fully resolved config, seeds and the
package version); a piece of points is written in one transaction once its
training has finished, so a kill at any moment loses at most the piece being
computed, and a rerun skips every point already there. The journal is SQLite's
rollback journal (``journal_mode=DELETE``), not a write-ahead log, so after every
commit ``sweep.sqlite`` alone holds every stored point (copy it and nothing is lost).
A file that is not a readable store is a :class:`StoreError` that names it. A changed
config gives new fingerprints: its points are stored beside the old ones,
never mixed with them.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path

import numpy as np

SCHEMA = """
CREATE TABLE IF NOT EXISTS points (
    key TEXT PRIMARY KEY,      -- fingerprint of the point's resolved config
    sweep TEXT NOT NULL,       -- the sweep's name (config stem)
    variant TEXT NOT NULL,
    point TEXT NOT NULL,       -- JSON {axis: value}
    config TEXT NOT NULL,      -- JSON of the resolved config
    result TEXT NOT NULL,      -- JSON of the training result (arrays as lists)
    created REAL NOT NULL DEFAULT (julianday('now'))
)
"""
RESULT_KEYS = ("iteration", "eval_return", "explore_return", "theta", "rollouts", "env_steps")


def fingerprint(resolved: dict, version: str) -> str:
    text = json.dumps({"config": resolved, "version": version}, sort_keys=True, default=float)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class StoreError(ValueError):
    """The sweep store cannot be read (the message names the file and what to do)."""


class Store:
    """``with Store(path) as s: s.has(key); s.put(...); s.rows()``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, timeout=60)
            self.db.execute("PRAGMA journal_mode=DELETE")
            self.db.execute(SCHEMA)
            self.db.commit()
            self.db.execute("SELECT key, sweep, variant, point, result FROM points LIMIT 1")
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{self.path} is not a readable sweep store ({e}): move it away "
                             "(the sweep then starts afresh) or give another --out") from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.db.close()

    def has(self, key: str) -> bool:
        return self.db.execute("SELECT 1 FROM points WHERE key = ?", (key,)).fetchone() is not None

    def put_many(self, rows) -> None:
        """``rows``: ``(key, sweep, variant, point, config, result)``; one transaction (a full
        disk or a read-only file is a :class:`StoreError`, and the store keeps what it had)."""
        rows = [(k, sw, v, json.dumps(p, sort_keys=True), json.dumps(c, default=float),
                 json.dumps({n: np.asarray(r[n]).tolist() for n in RESULT_KEYS}))
                for k, sw, v, p, c, r in rows]
        try:
            with self.db:
                self.db.executemany(
                    "INSERT OR IGNORE INTO points (key, sweep, variant, point, config, result) "
                    "VALUES (?, ?, ?, ?, ?, ?)", rows)
        except sqlite3.DatabaseError as e:
            raise StoreError(f"cannot store {len(rows)} point(s) in {self.path}: {e} (the points "
                             "stored before are kept; free the space and rerun the same command "
                             "to train the rest)") from None

    def rows(self, sweep: str | None = None) -> list[dict]:
        q = "SELECT key, sweep, variant, point, result FROM points"
        args = ()
        if sweep is not None:
            q, args = q + " WHERE sweep = ?", (sweep,)
        out = []
        try:
            found = self.db.execute(q + " ORDER BY rowid", args).fetchall()
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{self.path}: reading the stored points failed ({e}): move it "
                             "away (the sweep then starts afresh) or give another --out") from None
        for key, sw, variant, point, result in found:
            try:
                res = {k: np.asarray(v) for k, v in json.loads(result).items()}
                missing = [k for k in RESULT_KEYS if k not in res]
                if missing:
                    raise ValueError(f"no {missing[0]}")
                point = json.loads(point)
                if not isinstance(point, dict):
                    raise ValueError("its point is not an object")
            except (ValueError, TypeError, AttributeError) as e:
                raise StoreError(f"{self.path}: point {key} is garbled ({e}): move the file "
                                 "away or give another --out") from None
            out.append(dict(key=key, sweep=sw, variant=variant, point=point, result=res))
        return out
