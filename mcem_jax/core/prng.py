"""Random-number generators: a cheap counter hash (the default) and JAX's threefry.

``train.prng = "hash"`` (the default; ``"threefry"`` names JAX's own) keys every seed with :data:`HASH`, a JAX PRNG implementation
(``jax.extend.random.define_prng_impl``) whose bits are two rounds of the murmur3 finaliser over
a Weyl sequence of counters, keyed by two 32-bit words:

    bits_i = fmix32(fmix32(i * 0x9E3779B9 ^ k0) + k1)

``split`` and ``fold_in`` derive new keys through the same hash. It costs about a twelfth of
threefry per value (docs/benchmarks.md), and most of an update's time on a CPU is random numbers. It
is not a cryptographic generator. Its stream as the engine draws it (a key per step) passed
dieharder's whole battery (docs/prng_battery.md, ``scripts/prng_stream.py``); the tests check
its normal draws' moments, and that learning with it matches threefry's statistically. Another stream means other numbers than threefry's for the same seed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import define_prng_impl

PRNGS = ("threefry", "hash")
_U = jnp.uint32


def _fmix(h):
    h = (h ^ (h >> 16)) * _U(0x85EBCA6B)
    h = (h ^ (h >> 13)) * _U(0xC2B2AE35)
    return h ^ (h >> 16)


def _mix(k0, k1, counters):
    return _fmix(_fmix(counters * _U(0x9E3779B9) ^ k0) + k1)


def _seed(seed):
    s = jnp.asarray(seed).astype(_U)
    return jnp.stack([_fmix(s + _U(0x243F6A88)), _fmix(s ^ _U(0xB7E15162))])


def _split(key, shape):
    n = int(np.prod(shape)) if shape else 1
    words = _mix(key[0] ^ _U(0x5851F42D), key[1], jnp.arange(2 * n, dtype=_U))
    return words.reshape(tuple(shape) + (2,))


def _fold_in(key, data):
    d = jnp.asarray(data).astype(_U)
    return jnp.stack([_mix(key[0], key[1] ^ _U(0x632BE5AB), d),
                      _mix(key[1], key[0] ^ _U(0x1B873593), d)])


def _random_bits(key, bit_width, shape):
    n = int(np.prod(shape)) if shape else 1
    lo = _mix(key[0], key[1], jnp.arange(n, dtype=_U)).reshape(shape)
    if bit_width == 32:
        return lo
    if bit_width in (8, 16):
        return lo.astype(jnp.uint8 if bit_width == 8 else jnp.uint16)
    hi = _mix(key[1], key[0], jnp.arange(n, dtype=_U)).reshape(shape)
    return (hi.astype(jnp.uint64) << 32) | lo.astype(jnp.uint64)


HASH = define_prng_impl(key_shape=(2,), seed=_seed, split=_split, random_bits=_random_bits,
                        fold_in=_fold_in, name="mcem_hash")


def impl(name: str):
    """The ``impl=`` argument of ``jax.random.key`` for ``train.prng`` (None: JAX's default)."""
    if name not in PRNGS:
        raise ValueError(f"train.prng must be one of {PRNGS}, got {name!r}")
    return None if name == "threefry" else HASH


def key(seed: int, name: str = "threefry"):
    return jax.random.key(seed, impl=impl(name))
