"""Draws from uniforms that the caller supplies.

The training loop (``agents.loop``) draws all the randomness of K environment steps of a
seed in one PRNG call and hands each consumer its uniforms in [0, 1): on CPU every threefry
call is a rolled loop of many small kernels, and one call per use per step (epsilon test,
random action, noise, start region, candidate coin) cost more than the environment step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
