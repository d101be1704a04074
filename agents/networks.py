"""The thesis's networks (Appendix A.1): 15 inputs, two hidden ReLU layers of 64, then the
head (9 Q-values, 9 actor logits, 1 critic value), with an optional fixed input scaling."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from racetrack_jax import Racetrack

MAX_WIDTH = 4096  # units per hidden layer: wider is no network of this task, and its memory is unchecked


class MLP(nn.Module):
    """``x * scale`` through Dense-ReLU layers of ``hidden`` widths (with ``layer_norm``,
    Dense-LayerNorm-ReLU) and a linear head."""

    out: int
    hidden: Sequence[int] = (64, 64)
    scale: tuple[float, ...] | None = None
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        if self.scale is not None:
            x = x * jnp.asarray(self.scale, jnp.float32)
        for width in self.hidden:
            x = nn.Dense(width)(x)
            x = nn.relu(nn.LayerNorm()(x) if self.layer_norm else x)
        return nn.Dense(self.out)(x)


def input_scale(env: Racetrack) -> tuple[float, ...]:
    """Fixed observation scaling for a track (``scale_inputs``: off for DQN, on for PPO): positions
    and goal offsets by the map's size, velocities by the speed bound, wall distances by the
    longest side, so that every input lies in [-1, 1]; a constant, so the network is the
    same function class of the state. DQN learned no better with it, PPO clearly worse
    without it (``python -m experiments.scaling``; figures in docs/measurements.md)."""
    height, width = env.track.shape
    side, speed = float(max(height, width)), float(env.max_speed + 1)
    return tuple(
        float(v)
        for v in np.array(
            [1 / height, 1 / width, 1 / speed, 1 / speed]
            + [1 / side] * 8
            + [1 / height, 1 / width, 1 / (height + width)]
        )
    )
