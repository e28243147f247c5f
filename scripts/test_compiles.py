"""Where a test tier's time goes: the per-test rows that ``pytest --compile-report=DIR``
wrote (tests/conftest.py), summed by file, with the tests that compile the most.

    python -m pytest -m "not slow" -n auto --compile-report=/tmp/tier
    python scripts/test_compiles.py /tmp/tier [--top 20]

"compile" is XLA's backend compile (``/jax/core/compile/backend_compile_duration``);
"trace + lower" is JAX's tracing and lowering to StableHLO; "misses" are programs the
compilation cache did not hold (each compiled here), "hits" the ones it loaded.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

COMPILE = "/jax/core/compile/backend_compile_duration"
TRACE = ("/jax/core/compile/jaxpr_trace_duration",
         "/jax/core/compile/jaxpr_to_mlir_module_duration")
MISSES, HITS = "/jax/compilation_cache/cache_misses#n", "/jax/compilation_cache/cache_hits#n"


def short(nodeid: str) -> str:
    """``tests/test_x.py::test_y[a/b]`` as ``test_x.py::test_y[a/b]``."""
    path, _, rest = nodeid.partition("::")
    return path.rsplit("/", 1)[-1] + ("::" + rest if rest else "")


def rows_of(folder: Path) -> list[dict]:
    return [json.loads(line) for f in sorted(folder.glob("*.jsonl"))
            for line in f.read_text().splitlines() if line.strip()]


def summary(rows: list[dict], top: int) -> str:
    col = lambda r: (r["seconds"], r.get(COMPILE, 0.0), sum(r.get(t, 0.0) for t in TRACE),
                     r.get(MISSES, 0), r.get(HITS, 0))
    files = defaultdict(lambda: [0, 0.0, 0.0, 0.0, 0, 0])
    for r in rows:
        f = files[short(r["test"]).split("::")[0]]
        f[0] += 1
        for i, v in enumerate(col(r)):
            f[i + 1] += v
    total = [sum(f[i] for f in files.values()) for i in range(6)]
    head = ("| {} | tests | seconds | compile | trace + lower | misses | hits |\n"
            "|---|---|---|---|---|---|---|")
    line = "| {} | {} | {:.0f} | {:.0f} | {:.0f} | {} | {} |"
    out = [head.format("file")]
    out += [line.format(name, *f) for name, f in sorted(files.items(), key=lambda x: -x[1][1])]
    out.append(line.format("**all**", *total))
    out += ["", head.format("test").replace("| tests ", "").replace("|---|---|", "|---|", 1)]
    for r in sorted(rows, key=lambda r: -r.get(COMPILE, 0.0))[:top]:
        s, c, t, m, h = col(r)
        out.append(f"| {short(r['test'])} | {s:.1f} | {c:.1f} | {t:.1f} | {m} | {h} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--top", type=int, default=15, help="tests listed (most compile first)")
    args = ap.parse_args(argv)
    rows = rows_of(args.folder)
    if not rows:
        ap.exit(2, f"test_compiles.py: error: no rows in {args.folder}/*.jsonl\n")
    print(summary(rows, args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
