"""The policy protocol: a deterministic policy is a pytree callable on observations,
``policy(obs float32[..., 15]) -> int32[...]`` actions, or, with ``timed = True``,
``policy(obs, t)`` (a plan that depends on the steps taken). The learners hand out
``GreedyPolicy``s, the model checker (``dsmc``) evaluates any policy of this protocol, so
both depend on this module and not on each other.

Parameters are pytree leaves, so a jitted evaluation takes a new network's parameters
without recompiling, and the same objects run inside the training loop's jit.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from racetrack_jax.env import NOOP_ACTION


@struct.dataclass
class GreedyPolicy:
    """argmax over ``apply_fn(params, obs)``: Q-values (DQN) or actor logits (PPO)."""

    apply_fn: Callable = struct.field(pytree_node=False)
    params: Any

    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.argmax(self.apply_fn(self.params, obs), axis=-1).astype(jnp.int32)


@struct.dataclass
class SampledPolicy:
    """The stochastic policy softmax(``apply_fn(params, obs)``): a PPO actor as it acts in
    training, where ``GreedyPolicy`` of the same logits is its argmax. ``probabilities(obs)
    -> float32[..., 9]``; ``dsmc.exact`` evaluates it exactly (the chain's moves mixed by
    these probabilities). It is not callable on observations: DSMC's rollouts and the
    training loop's stages take deterministic policies."""

    apply_fn: Callable = struct.field(pytree_node=False)
    params: Any
    stochastic = True

    @classmethod
    def of(cls, greedy: GreedyPolicy) -> SampledPolicy:
        """The sampled policy of a greedy policy's logits (a stored PPO snapshot)."""
        return cls(apply_fn=greedy.apply_fn, params=greedy.params)

    def probabilities(self, obs: jax.Array) -> jax.Array:
        return jax.nn.softmax(self.apply_fn(self.params, obs), axis=-1)


def is_stochastic(policy) -> bool:
    """Whether ``policy`` gives action probabilities (``SampledPolicy``) instead of actions."""
    return getattr(policy, "stochastic", False)


@struct.dataclass
class TablePolicy:
    """An action per state of a state space (``dsmc.exact.StateSpace``: ``index`` maps
    (pos, vel) to a state index, -1 outside); no-op elsewhere."""

    index: Any  # the space's dense (pos, vel) -> state index lookup
    actions: jax.Array  # int32[S]

    def __call__(self, obs: jax.Array) -> jax.Array:
        state = self.index(obs[..., :2].astype(jnp.int32), obs[..., 2:4].astype(jnp.int32))
        return jnp.where(state >= 0, self.actions[jnp.maximum(state, 0)], NOOP_ACTION).astype(jnp.int32)


@struct.dataclass
class TimedTablePolicy:
    """An action per (step t, state of a ``StateSpace``): ``policy(obs, t)``; no-op outside
    the space, the last row for t beyond the table. ``dsmc.optimal``'s GRP-optimal plan."""

    index: Any
    actions: jax.Array  # int32[T, S]: row t is the action after t steps
    timed = True

    def __call__(self, obs: jax.Array, t: jax.Array) -> jax.Array:
        state = self.index(obs[..., :2].astype(jnp.int32), obs[..., 2:4].astype(jnp.int32))
        row = jnp.clip(t, 0, self.actions.shape[0] - 1)
        found = self.actions[row, jnp.maximum(state, 0)]
        return jnp.where(state >= 0, found, NOOP_ACTION).astype(jnp.int32)


def is_timed(policy) -> bool:
    """Whether ``policy`` takes the step count: ``policy(obs, t)`` instead of ``policy(obs)``."""
    return getattr(policy, "timed", False)


def act(policy, obs: jax.Array, t: jax.Array) -> jax.Array:
    """The policy's actions at observations ``obs`` after ``t`` steps (t ignored by
    stationary policies)."""
    return policy(obs, t) if is_timed(policy) else policy(obs)


@struct.dataclass
class FunctionPolicy:
    """A plain function of observations, held static (it compiles once per function object)."""

    fn: Callable = struct.field(pytree_node=False)

    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.asarray(self.fn(obs), jnp.int32)


def as_policy(policy) -> Any:
    """Policies from this module pass through; a bare function becomes a FunctionPolicy."""
    if isinstance(policy, GreedyPolicy | SampledPolicy | TablePolicy | TimedTablePolicy | FunctionPolicy):
        return policy
    if callable(policy):
        return FunctionPolicy(fn=policy)
    raise TypeError(f"a policy must be callable on observations, got {type(policy).__name__}")
