"""Raw 32-bit output of one of the engine's generators on stdout, for a test battery.

    python scripts/prng_stream.py --prng hash --mode steps | dieharder -a -g 200

``dieharder -g 200`` reads raw bits from stdin. Two streams:

``steps``   the way a rollout draws: step ``t``'s key is ``fold_in(key, t)``, split in two,
            and each half draws 4 words (exploration and noise of one step); the stream is
            those words, step after step. Many keys, few counters each: the hard case for a
            counter hash.
``block``   one key per block of 2^20 words (``fold_in(key, j)``), its counters 0..2^20-1.

It writes until the reader closes the pipe.
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from mcem_jax import prng

STEPS = 1 << 18          # steps per JAX call (``steps``); 8 words each


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prng", choices=prng.PRNGS, default="hash")
    ap.add_argument("--mode", choices=("steps", "block"), default="steps")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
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
