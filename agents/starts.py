"""Pluggable start regions of the training loop (``agents.loop``): the table an episode
draws its start state from, one per seed, and the task's own (the start line, or every free
cell with random restart). ESR's stages replace it (``dsmc.esr.stages``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from racetrack_jax import EnvParams, Racetrack


@struct.dataclass
class Starts:
    """Start regions of one seed: an episode draws a region with probability ``prob``
    (``cdf`` is its running sum) and starts in its state; transitions are stored with the
    region's ``priority`` (EPR)."""

    pos: jax.Array  # int32[R, 2]
    vel: jax.Array  # int32[R, 2]
    prob: jax.Array  # float32[R], sums to 1
    priority: jax.Array  # float32[R]
    cdf: jax.Array  # float32[R]

    def with_prob(self, prob: jax.Array) -> Starts:
        return self.replace(prob=prob, cdf=jnp.cumsum(prob, -1))


def make_starts(pos, vel, prob, priority) -> Starts:
    prob = jnp.asarray(prob, jnp.float32)
    return Starts(
        pos=jnp.asarray(pos, jnp.int32),
        vel=jnp.asarray(vel, jnp.int32),
        prob=prob,
        priority=jnp.asarray(priority, jnp.float32),
        cdf=jnp.cumsum(prob, -1),
    )


def uniform_starts(cells) -> Starts:
    """Each of ``cells`` (int[R, 2]) at rest, drawn with probability 1/R, priority 1."""
    n = len(cells)
    return make_starts(cells, np.zeros_like(cells), np.full(n, 1.0 / n), np.ones(n))


def default_starts(env: Racetrack, params: EnvParams) -> Starts:
    """The task's own initial distribution: start cells at rest, or every free cell at
    rest with random restart (the same distribution as ``Racetrack.reset``)."""
    return uniform_starts(env.track.free_cells if bool(params.random_start) else env.track.start_cells)
