"""Draws from random words that the caller supplies, and the one call that makes them.

The training loop (``agents.loop``) draws all the randomness of a chunk of K environment
steps and its gradient update (epsilon tests, random actions, noise, start regions,
candidate coins, the minibatch) in one ``split_words`` call per seed and hands each
consumer its uniforms in [0, 1) (``to_uniform``) or its words. ``jax.random`` lowers each
threefry call on CPU to a rolled loop of about 25 small kernels; ``split_words`` is the same
cipher written out (``racetrack_jax.prng``), so XLA fuses it into the kernels that read the
words and a draw costs no kernel of its own (the kernel counts are in
``docs/measurements.md``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from racetrack_jax.prng import threefry2x32, to_uniform

__all__ = ["below", "categorical", "from_cdf", "integer", "split_words", "to_uniform"]


def split_words(key: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """(a new key, uint32[n] words) from a typed PRNG key in one fused Threefry call: the
    cipher of counters 0 .. 2m - 1 (m = ceil((n + 2) / 2)), as ``jax.random.split``
    enciphers its counters; the first two words are the new key's data."""
    m = (n + 3) // 2
    count = jnp.arange(2 * m, dtype=jnp.uint32)
    y0, y1 = threefry2x32(jax.random.key_data(key), count[:m], count[m:])
    words = jnp.concatenate([y0, y1])
    return jax.random.wrap_key_data(words[:2], impl=jax.random.key_impl(key)), words[2 : n + 2]


def integer(u: jax.Array, n: int) -> jax.Array:
    """int32 uniform in {0, ..., n - 1} from a uniform u in [0, 1)."""
    return jnp.minimum(jnp.floor(u * n), n - 1).astype(jnp.int32)


def below(bits: jax.Array, n: jax.Array) -> jax.Array:
    """int32 floor(bits * n / 2^32) for uint32 ``bits`` and 1 <= n < 2^31: the high word of
    a 32 x 32-bit product, in 16-bit halves. Each value in {0, ..., n - 1} gets floor or
    ceil of 2^32 / n of the bit patterns (relative bias < n / 2^32: 0.2% at 10^7); one
    PRNG word per draw, where ``jax.random.randint`` takes two (docs/measurements.md)."""
    n = jnp.asarray(n).astype(jnp.uint32)
    bits_hi, bits_lo = bits >> 16, bits & 0xFFFF
    n_hi, n_lo = n >> 16, n & 0xFFFF
    mid = bits_hi * n_lo + ((bits_lo * n_lo) >> 16)
    mid2 = bits_lo * n_hi + (mid & 0xFFFF)
    return (bits_hi * n_hi + (mid >> 16) + (mid2 >> 16)).astype(jnp.int32)


def from_cdf(cdf: jax.Array, u: jax.Array) -> jax.Array:
    """int32 index i with probability (cdf[i] - cdf[i-1]) / cdf[-1] (inverse CDF of the
    non-decreasing ``cdf``, float[R]) from a uniform u; never an entry of zero weight, even
    where rounding puts u * cdf[-1] at cdf[-1]. Both searches compare against every entry:
    one fused kernel each, where a binary search is one small kernel per halving (on CPU a
    kernel's fixed cost outweighs R comparisons; the training loop draws a region every step)."""
    last = jnp.searchsorted(cdf, cdf[-1], side="left", method="compare_all")  # last positive weight
    index = jnp.searchsorted(cdf, u * cdf[-1], side="right", method="compare_all")
    return jnp.minimum(index, last).astype(jnp.int32)


def categorical(weights: jax.Array, u: jax.Array) -> jax.Array:
    """int32 index i with probability weights[i] / sum(weights), weights >= 0."""
    return from_cdf(jnp.cumsum(weights), u)
