"""``jax.random``'s default draws (Threefry-2x32, partitionable counters) written out round
by round, bit for bit the same values: ``bits``, ``uniform``, ``fold_in``.

Why: on CPU, JAX lowers each threefry call to a rolled loop of about 25 small kernels;
written out elementwise, XLA fuses the cipher into the kernels that read its output (on an
accelerator too; docs/measurements.md has the timing). The equality with
``jax.random`` holds under its default ``jax_threefry_partitionable = True``
(tests/test_env.py checks it).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def threefry2x32(key: jax.Array, x0: jax.Array, x1: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Threefry-2x32 with 20 rounds (Salmon et al. 2011) of the uint32 counter pairs (x0, x1)
    under the uint32[2] key data: ``jax.extend.random.threefry_2x32(key, concat(x0, x1))``
    as two halves."""
    ks = (key[0], key[1], key[0] ^ key[1] ^ _PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for group in range(5):
        for r in _ROTATIONS[group % 2]:
            x0 = x0 + x1
            x1 = x0 ^ ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r)))
        x0 = x0 + ks[(group + 1) % 3]
        x1 = x1 + ks[(group + 2) % 3] + np.uint32(group + 1)
    return x0, x1


def bits(key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
    """uint32 words of a typed PRNG key: ``jax.random.bits(key, shape)``."""
    n = math.prod(shape)
    if n >= 2**32:
        raise ValueError(f"at most 2^32 - 1 words per draw, got {n}")
    y0, y1 = threefry2x32(jax.random.key_data(key), jnp.zeros(n, jnp.uint32), jnp.arange(n, dtype=jnp.uint32))
    return (y0 ^ y1).reshape(shape)


def to_uniform(words: jax.Array) -> jax.Array:
    """float32 uniforms in [0, 1) from uint32 words (their top 23 bits as the mantissa, as
    ``jax.random.uniform`` makes them)."""
    mantissa = (words >> np.uint32(9)) | np.uint32(0x3F800000)
    return jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0


def uniform(key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
    """float32 uniforms in [0, 1): ``jax.random.uniform(key, shape)``."""
    return to_uniform(bits(key, shape))


def fold_in(key: jax.Array, data: jax.Array) -> jax.Array:
    """``jax.random.fold_in(key, data)`` for data in [0, 2^32)."""
    y0, y1 = threefry2x32(jax.random.key_data(key), jnp.uint32(0), jnp.asarray(data, jnp.uint32))
    return jax.random.wrap_key_data(jnp.stack([y0, y1]), impl=jax.random.key_impl(key))
