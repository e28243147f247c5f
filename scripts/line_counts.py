"""Line counts of the training and rollout code's main pieces at git revisions, as a Markdown
table (docs/design.md, "One driver"):

    python scripts/line_counts.py 2f08ad5 HEAD

A function or class is counted from its ``def``/``class`` line to its last line (docstring
and comments included); a file, whole. ``-`` where a revision has no such piece.
"""

from __future__ import annotations

import ast
import subprocess
import sys

PIECES = [("mcem_jax/algorithms/em.py", "make_em"), ("mcem_jax/algorithms/em.py", "finish"),
          ("mcem_jax/rollout.py", "_run"), ("mcem_jax/train.py", "_train"),
          ("mcem_jax/train.py", "_train_external"), ("mcem_jax/session.py", "Session"),
          ("mcem_jax/statistics.py", "stats_from_steps")]
FILES = ["mcem_jax/baselines/black_box.py", "mcem_jax/baselines/cem.py",
         "mcem_jax/baselines/evosax_strategies.py", "mcem_jax/baselines/finite_differences.py",
         "mcem_jax/driver.py", "mcem_jax/accel/base.py"]


def source(rev: str, path: str) -> str | None:
    got = subprocess.run(["git", "show", f"{rev}:{path}"], capture_output=True, text=True)
    return got.stdout if got.returncode == 0 else None


def span(text: str | None, name: str) -> int | None:
    if text is None:
        return None
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name == name:
            return node.end_lineno - node.lineno + 1
    return None


def main(revs: list[str]) -> int:
    if not revs:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    rows = [(f"`{p.split('/')[-1]}` `{n}`", [span(source(r, p), n) for r in revs])
            for p, n in PIECES]
    rows += [(f"`{p.split('mcem_jax/')[-1]}`", [None if (t := source(r, p)) is None
                                                else len(t.splitlines()) for r in revs])
             for p in FILES]
    print("| piece | " + " | ".join(revs) + " |")
    print("|---|" + "---:|" * len(revs))
    for name, counts in rows:
        print(f"| {name} | " + " | ".join("-" if c is None else str(c) for c in counts) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
