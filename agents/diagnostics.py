"""Per-call learner metrics (a learning curve, and the run's divergence check)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class LearnerMetrics:
    """Per-call learning-curve metrics (``reset_metrics`` starts a new call)."""

    loss_sum: jax.Array  # float32: sum of the minibatch losses
    steps: jax.Array  # int32: gradient steps
    q_abs_max: jax.Array  # float32: max |Q(s, a)| over the minibatches (divergence shows here)

    @staticmethod
    def zero() -> LearnerMetrics:
        return LearnerMetrics(loss_sum=jnp.float32(0), steps=jnp.int32(0), q_abs_max=jnp.float32(0))


def all_finite(tree) -> jax.Array:
    """bool: every floating leaf of ``tree`` is finite (one reduction per leaf)."""
    leaves = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


def diagnostics(metrics: LearnerMetrics, params) -> dict:
    """Per-call metrics for the records: mean loss, max |Q| (max |V| for PPO), and whether
    the network parameters ``params`` are all finite (the run's divergence check)."""
    return {
        "loss": metrics.loss_sum / jnp.maximum(metrics.steps, 1),
        "q_abs_max": metrics.q_abs_max,
        "params_finite": all_finite(params),
    }
