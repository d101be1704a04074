"""Draws from random words that the caller supplies, and the one call that makes them.

The training loop (``agents.loop``) draws all the randomness of a chunk of K environment
steps and its gradient update (epsilon tests, random actions, noise, start regions,
candidate coins, the minibatch) in one ``split_words`` call per seed and hands each
consumer its uniforms in [0, 1) or its words. ``jax.random`` lowers each threefry call on
CPU to a rolled loop of about 25 small kernels; ``split_words`` is the same Threefry-2x32
written out round by round, elementwise, so XLA fuses it into the kernels that read the
words and a draw costs no kernel of its own (on maze, 1 seed: ~325 kernels per chunk of 4
steps and its update before, ~225 after; ``docs/measurements.md``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def threefry2x32(key: jax.Array, x0: jax.Array, x1: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Threefry-2x32 with 20 rounds (Salmon et al. 2011, the cipher of ``jax.random``'s
    default PRNG) of the uint32 counter pairs (x0, x1) under the uint32[2] ``key``:
    ``jax.extend.random.threefry_2x32(key, concat(x0, x1))`` as two halves, unrolled."""
    ks = (key[0], key[1], key[0] ^ key[1] ^ _PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for group in range(5):
        for r in _ROTATIONS[group % 2]:
            x0 = x0 + x1
            x1 = x0 ^ ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r)))
        x0 = x0 + ks[(group + 1) % 3]
        x1 = x1 + ks[(group + 2) % 3] + np.uint32(group + 1)
    return x0, x1


def split_words(key: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """(a new key, uint32[n] words) from a typed PRNG key in one fused Threefry call: the
    cipher of counters 0 .. 2m - 1 (m = ceil((n + 2) / 2)), as ``jax.random.split``
    enciphers its counters; the first two words are the new key's data."""
    m = (n + 3) // 2
    count = jnp.arange(2 * m, dtype=jnp.uint32)
    y0, y1 = threefry2x32(jax.random.key_data(key), count[:m], count[m:])
    words = jnp.concatenate([y0, y1])
    return jax.random.wrap_key_data(words[:2], impl=jax.random.key_impl(key)), words[2 : n + 2]


def uniform(bits: jax.Array) -> jax.Array:
    """float32 uniforms in [0, 1) from uint32 words (their top 23 bits as the mantissa, as
    ``jax.random.uniform`` makes them)."""
    mantissa = (bits >> np.uint32(9)) | np.uint32(0x3F800000)
    return jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0


def integer(u: jax.Array, n: int) -> jax.Array:
    """int32 uniform in {0, ..., n - 1} from a uniform u in [0, 1)."""
    return jnp.minimum(jnp.floor(u * n), n - 1).astype(jnp.int32)


def below(bits: jax.Array, n: jax.Array) -> jax.Array:
    """int32 floor(bits * n / 2^32) for uint32 ``bits`` and 1 <= n < 2^31: the high word of
    a 32 x 32-bit product, in 16-bit halves. Each value in {0, ..., n - 1} gets floor or
    ceil of 2^32 / n of the bit patterns (relative bias < n / 2^32: 0.2% at 10^7); one
    PRNG word per draw, where ``jax.random.randint`` takes two (measured ~1.6x its cost)."""
    n = jnp.asarray(n).astype(jnp.uint32)
    bits_hi, bits_lo = bits >> 16, bits & 0xFFFF
    n_hi, n_lo = n >> 16, n & 0xFFFF
    mid = bits_hi * n_lo + ((bits_lo * n_lo) >> 16)
    mid2 = bits_lo * n_hi + (mid & 0xFFFF)
    return (bits_hi * n_hi + (mid >> 16) + (mid2 >> 16)).astype(jnp.int32)


def from_cdf(cdf: jax.Array, u: jax.Array) -> jax.Array:
    """int32 index i with probability (cdf[i] - cdf[i-1]) / cdf[-1] (inverse CDF of the
    non-decreasing ``cdf``, float[R]) from a uniform u; never an entry of zero weight, even
    where rounding puts u * cdf[-1] at cdf[-1]."""
    last = jnp.searchsorted(cdf, cdf[-1], side="left")  # the last entry of positive weight
    index = jnp.searchsorted(cdf, u * cdf[-1], side="right", method="scan_unrolled")
    return jnp.minimum(index, last).astype(jnp.int32)


def categorical(weights: jax.Array, u: jax.Array) -> jax.Array:
    """int32 index i with probability weights[i] / sum(weights), weights >= 0."""
    return from_cdf(jnp.cumsum(weights), u)
