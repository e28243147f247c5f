"""bench.py's targets of two records side by side, as a Markdown table (docs/design.md,
"Layers": the layout's "no slower"):

    python scripts/bench.py --only targets steady latency --out /tmp/before   # at one commit
    python scripts/bench.py --only targets steady latency --out /tmp/after    # at another
    python scripts/bench_compare.py /tmp/before.json /tmp/after.json [B2.json A2.json ...]

Each target is read off its record by this checkout's ``bench.target_rows``; a target a record
lacks is ``-``. More pairs (rounds run alternately, before then after) give more columns.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench import target_rows  # noqa: E402


def table(records: list[dict]) -> str:
    got = [{t: r for t, r, _ in target_rows(rec)} for rec in records]
    names = list(dict.fromkeys(t for g in got for t in g))
    heads = [f"{rec.get('commit', '?')} ({'before' if i % 2 == 0 else 'after'}, round "
             f"{i // 2 + 1})" for i, rec in enumerate(records)]
    out = ["| target | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(records)]
    for t in names:
        out.append(f"| {t} | " + " | ".join(g.get(t, "-") for g in got) + " |")
    return "\n".join(out)


def main() -> None:
    if len(sys.argv) < 3 or len(sys.argv) % 2 == 0:
        sys.exit("usage: bench_compare.py BEFORE.json AFTER.json [BEFORE2.json AFTER2.json ...]")
    print(table([json.loads(Path(p).read_text()) for p in sys.argv[1:]]))


if __name__ == "__main__":
    main()
