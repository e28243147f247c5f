"""Raw 32-bit output of one of the engine's generators on stdout, for a test battery.

    python scripts/prng_stream.py --prng hash --mode steps | dieharder -a -g 200

``dieharder -g 200`` reads raw bits from stdin. Two streams:

``steps``   the way a rollout draws: step ``t``'s key is ``fold_in(key, t)``, split in two,
            and each half draws 4 words (exploration and noise of one step); the stream is
            those words, step after step. Many keys, few counters each: the hard case for a
            counter hash.
``block``   one key per block of 2^20 words (``fold_in(key, j)``), its counters 0..2^20-1.

It writes until the reader closes the pipe. ``--report RAW`` instead turns a saved dieharder
output into ``docs/prng_battery.md`` (every test's line, and the counts of each assessment),
and ``--retest`` adds the WEAK tests rerun one by one with ``-Y 1``:

    python scripts/prng_stream.py --mode steps | dieharder -a -g 200 > RAW
    python scripts/prng_stream.py --mode steps | dieharder -g 200 -d 203 -n 28 -Y 1 > RAW203
    python scripts/prng_stream.py --report RAW --mode steps --retest RAW203 ...
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax.core import prng
from mcem_jax.training.files import write_text

ROOT = Path(__file__).resolve().parents[1]
STEPS = 1 << 18          # steps per JAX call (``steps``); 8 words each


def report(raw: Path, args) -> int:
    """The battery's result as a page: one row per test, and the assessments counted."""
    import re
    import time

    from provenance import git_commit

    rows = [line for line in raw.read_text().splitlines()
            if re.match(r"\s*\w+\|\s*\d+\|", line)]
    counts = {k: sum(k in r for r in rows) for k in ("PASSED", "WEAK", "FAILED")}
    lines = ["# The counter hash through dieharder (generated)", "",
             f"`python scripts/prng_stream.py --prng {args.prng} --mode {args.mode} | "
             f"dieharder -a -g 200`, written up by `python scripts/prng_stream.py --report` at "
             f"commit {git_commit()} on {time.strftime('%Y-%m-%d')}. The stream is "
             f"`{args.mode}` (see the script). dieharder's own rule: a p-value below 0.000001 or "
             "above 0.999999 FAILS, one below 0.005 or above 0.995 is WEAK (one in a hundred "
             "tests is WEAK by chance).", "",
             f"Tests run: {len(rows)}; PASSED {counts['PASSED']}, WEAK {counts['WEAK']}, "
             f"FAILED {counts['FAILED']}. "
             + ("The battery ran to its last test (dab_monobit2)." if any(
                 "dab_monobit2" in r for r in rows) else
                "**Not complete**: these are the tests that had run when this page was "
                "written; the battery's last test (dab_monobit2) had not."), "",
             "| test | ntup | tsamples | psamples | p-value | assessment |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        cells = [c.strip() for c in r.split("|")]
        lines.append("| " + " | ".join(cells[:6]) + " |")
    if args.retest:
        # dieharder -Y 1 ("resolve ambiguity") adds p-samples to a WEAK test until it passes
        # or fails; each file is one such run, its last line the verdict
        lines += ["", "## The WEAK tests again, with `-Y 1`", "",
                  "`python scripts/prng_stream.py --prng "
                  f"{args.prng} --mode {args.mode} | dieharder -g 200 -d TEST -n NTUP -Y 1`: "
                  "each WEAK test rerun alone, on the stream from its start (other numbers "
                  "than it saw in the battery); with `-Y 1` dieharder adds 100 p-samples at a "
                  "time while a test stays WEAK, so the last line of each run is its verdict "
                  "(the raw outputs are `docs/prng_battery_retest_*.txt`):", "",
                  "| test | ntup | tsamples | psamples | p-value | assessment |",
                  "|---|---|---|---|---|---|"]
        for path in args.retest:
            again = [line for line in Path(path).read_text().splitlines()
                     if re.match(r"\s*\w+\|\s*\d+\|", line)]
            if not again:
                print(f"prng_stream.py: error: --retest {path}: no dieharder result in it",
                      file=sys.stderr)
                return 2
            cells = [c.strip() for c in again[-1].split("|")]
            lines.append("| " + " | ".join(cells[:6]) + " |")
    out = args.page
    write_text(out, "\n".join(lines) + "\n")     # whole or not at all
    print(f"wrote {out}: {len(rows)} tests, {counts}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prng", choices=prng.PRNGS, default="hash")
    ap.add_argument("--mode", choices=("steps", "block"), default="steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", type=Path, metavar="RAW",
                    help="write docs/prng_battery.md from this saved dieharder output")
    ap.add_argument("--page", type=Path, default=ROOT / "docs" / "prng_battery.md",
                    help="with --report: the page to write")
    ap.add_argument("--retest", type=Path, nargs="+", metavar="RAW_Y1",
                    help="with --report: saved outputs of single WEAK tests rerun with -Y 1")
    args = ap.parse_args(argv)
    if args.report:
        return report(args.report, args)
    key = prng.key(args.seed, args.prng)

    @jax.jit
    def steps(j):
        def one(t):
            a, b = jax.random.split(jax.random.fold_in(key, t))
            return jnp.concatenate([jax.random.bits(a, (4,), jnp.uint32),
                                    jax.random.bits(b, (4,), jnp.uint32)])
        return jax.vmap(one)(j * STEPS + jnp.arange(STEPS, dtype=jnp.uint32)).ravel()

    @jax.jit
    def block(j):
        return jax.random.bits(jax.random.fold_in(key, j), (1 << 20,), jnp.uint32)

    draw = steps if args.mode == "steps" else block
    out = sys.stdout.buffer
    j = 0
    try:
        while True:
            out.write(np.asarray(draw(jnp.uint32(j))).astype("<u4").tobytes())
            j += 1
    except (BrokenPipeError, KeyboardInterrupt):
        return 0


if __name__ == "__main__":
    sys.exit(main())
