"""Line counts of the engine's main pieces at git revisions, as Markdown tables
(docs/design.md, "One driver" and "Layers"):

    python scripts/line_counts.py 2f08ad5 HEAD            # the pieces
    python scripts/line_counts.py --folders 5c0abe5 HEAD  # lines per folder of mcem_jax/

A function or class is counted from its ``def``/``class`` line to its last line (docstring
and comments included); a file, whole. A piece is looked up at its path in the layout by
layers and, failing that, at its path before it (``mcem_jax/_moved.py``); ``-`` where a
revision has neither.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import Counter

# (paths, newest first; name)
PIECES = [(("mcem_jax/methods/em.py", "mcem_jax/algorithms/em.py"), "make_em"),
          (("mcem_jax/methods/em.py", "mcem_jax/algorithms/em.py"), "finish"),
          (("mcem_jax/core/rollout.py", "mcem_jax/rollout.py"), "_run"),
          (("mcem_jax/training/loop.py", "mcem_jax/train.py"), "_train"),
          (("mcem_jax/training/loop.py", "mcem_jax/train.py"), "_train_external"),
          (("mcem_jax/training/loop.py", "mcem_jax/train.py"), "_host_loop"),
          (("mcem_jax/experiments/session.py", "mcem_jax/session.py"), "Session"),
          (("mcem_jax/core/statistics.py", "mcem_jax/statistics.py"), "stats_from_steps")]
FILES = [("mcem_jax/methods/baselines/black_box.py", "mcem_jax/baselines/black_box.py"),
         ("mcem_jax/methods/baselines/cem.py", "mcem_jax/baselines/cem.py"),
         ("mcem_jax/methods/baselines/evosax_strategies.py",
          "mcem_jax/baselines/evosax_strategies.py"),
         ("mcem_jax/methods/baselines/finite_differences.py",
          "mcem_jax/baselines/finite_differences.py"),
         ("mcem_jax/training/driver.py", "mcem_jax/driver.py"),
         ("mcem_jax/methods/accel/base.py", "mcem_jax/accel/base.py"),
         ("mcem_jax/training/loop.py", "mcem_jax/train.py"),
         ("mcem_jax/cli/__init__.py", "mcem_jax/cli.py")]


def source(rev: str, paths) -> str | None:
    for path in paths:
        got = subprocess.run(["git", "show", f"{rev}:{path}"], capture_output=True, text=True)
        if got.returncode == 0:
            return got.stdout
    return None


def span(text: str | None, name: str) -> int | None:
    if text is None:
        return None
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name == name:
            return node.end_lineno - node.lineno + 1
    return None


def folders(rev: str) -> tuple[Counter, Counter]:
    """Lines and ``.py`` files per folder of ``mcem_jax/`` at ``rev``."""
    names = subprocess.run(["git", "ls-tree", "-r", "--name-only", rev, "mcem_jax"],
                           capture_output=True, text=True, check=True).stdout.split()
    lines, files = Counter(), Counter()
    for name in names:
        if name.endswith(".py"):
            folder = name.rsplit("/", 1)[0] + "/"
            lines[folder] += len(source(rev, [name]).splitlines())
            files[folder] += 1
    return lines, files


def table(header: list[str], rows) -> None:
    print("| " + " | ".join(header) + " |")
    print("|---|" + "---:|" * (len(header) - 1))
    for name, cells in rows:
        print(f"| {name} | " + " | ".join("-" if c is None else str(c) for c in cells) + " |")


def main(argv: list[str]) -> int:
    by_folder = argv[:1] == ["--folders"]
    revs = argv[1:] if by_folder else argv
    if not revs:
        print(__doc__.strip().splitlines()[3].strip(), file=sys.stderr)
        return 2
    if by_folder:
        counts = [folders(r) for r in revs]
        names = sorted(set().union(*(c[0] for c in counts)))
        table(["folder"] + [f"{r} lines (files)" for r in revs],
              [(f"`{n}`", [f"{c[0][n]} ({c[1][n]})" if n in c[0] else None for c in counts])
               for n in names])
        return 0
    rows = [(f"`{p[0].split('/')[-1]}` `{n}`", [span(source(r, p), n) for r in revs])
            for p, n in PIECES]
    rows += [(f"`{p[0].split('mcem_jax/')[-1]}`",
              [None if (t := source(r, p)) is None else len(t.splitlines()) for r in revs])
             for p in FILES]
    table(["piece"] + revs, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
