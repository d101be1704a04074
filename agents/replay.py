"""Replay memory for one agent (vmap it over seeds): compact transitions and a sum tree.

States are stored as small integers (position, velocity) and turned back into the 15
observation features by table lookup when sampled (``Racetrack.observation``). A
transition takes 4 x 2 state entries + action + outcome + start region (int32) bytes:
14 bytes with int8 states (maps up to 127 cells a side), 22 with int16, plus 4 for its
leaf in the sum tree and ~0.6 for the inner nodes when prioritized.

The sum tree is our own (about 60 lines), with fan-out 8: a million leaves need 7 levels
instead of 20, each level reads one block of 8 siblings, and the inner nodes take 1/7 of
the leaves' memory instead of as much again. Every inner node is recomputed from its
children on each write: the totals cannot drift.
flashbax 0.1.3's prioritised flat buffer was checked (``python -m experiments.bench
replay``): it is correct by its own rule (a new item gets the running maximum priority),
but the thesis stores each new transition with a priority the caller computes (the TD
error for DQNPR, the start region's evaluation for EPR), which costs flashbax a second
priority write per step, and its flat buffer pairs consecutive adds into transitions (our
start-anywhere episodes need explicit next states).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents import sampling


@struct.dataclass
class Transition:
    pos: jax.Array  # int[2]
    vel: jax.Array
    action: jax.Array  # int32
    next_pos: jax.Array
    next_vel: jax.Array
    outcome: jax.Array  # env outcome after the step (0 running, 1 goal, 2 crash, 3 cap)
    region: jax.Array  # start region of the episode (caller's label)


FANOUT = 8  # children per node of the sum tree (8 measured fastest of 4, 8, 16, 32)
_UPPER = np.triu(np.ones((FANOUT, FANOUT), np.float32))  # x @ _UPPER: cumulative sums of x


@struct.dataclass
class Replay:
    data: Transition  # arrays with a leading capacity axis
    size: jax.Array  # int32: transitions stored (the buffer never wraps)
    tree: tuple[jax.Array, ...]  # sum tree levels, leaves first, root [1] last; () if uniform

    @property
    def capacity(self) -> int:
        return self.data.action.shape[0]

    @property
    def prioritized(self) -> bool:
        return len(self.tree) > 0


def _level_sizes(capacity: int) -> list[int]:
    """Sizes of the tree's levels, leaves first: each a multiple of FANOUT but the root."""
    sizes = [-(-capacity // FANOUT) * FANOUT]
    while sizes[-1] > 1:
        parents = -(-sizes[-1] // FANOUT)
        sizes.append(parents if parents == 1 else -(-parents // FANOUT) * FANOUT)
    return sizes


def replay_init(capacity: int, state_dtype=jnp.int8, prioritized: bool = False) -> Replay:
    """An empty buffer of ``capacity`` transitions (with a sum tree if ``prioritized``)."""
    if capacity < 1:
        raise ValueError(f"capacity must be positive, got {capacity}")
    pair = jnp.zeros((capacity, 2), state_dtype)
    data = Transition(
        pos=pair,
        vel=pair,
        action=jnp.zeros(capacity, jnp.int8),
        next_pos=pair,
        next_vel=pair,
        outcome=jnp.zeros(capacity, jnp.int8),
        region=jnp.zeros(capacity, jnp.int32),
    )
    tree = tuple(jnp.zeros(n, jnp.float32) for n in _level_sizes(capacity)) if prioritized else ()
    return Replay(data=data, size=jnp.int32(0), tree=tree)


def _children(level: jax.Array, parent: jax.Array) -> jax.Array:
    """float32[..., FANOUT]: the children (in ``level``) of nodes ``parent`` of the level above."""
    return level.reshape(-1, FANOUT)[parent]


def _set_leaves(tree, leaves: jax.Array, values: jax.Array, valid: jax.Array = True):
    """Set leaves (indices into the data; entries not ``valid`` are skipped) and recompute
    their ancestors from their children, level by level: exact sums, no drift, duplicates
    in ``leaves`` harmless."""
    valid = jnp.broadcast_to(valid, leaves.shape)
    drop = lambda level, node: jnp.where(valid, node, level.shape[0])  # out of bounds: dropped
    levels = [tree[0].at[drop(tree[0], leaves)].set(values, mode="drop")]
    node = leaves
    for level in tree[1:]:
        node = node // FANOUT
        sums = _children(levels[-1], node).sum(-1)
        levels.append(level.at[drop(level, node)].set(sums, mode="drop"))
    return tuple(levels)


def replay_add(replay: Replay, items: Transition, priorities: jax.Array, active: jax.Array) -> Replay:
    """Append the ``active`` ones of k transitions (leading axis k) with their priorities
    (ignored when uniform): one scatter per column for a whole chunk of environment steps.
    A full buffer drops new transitions (size it from the run: episodes x max_steps)."""
    active = jnp.asarray(active, bool)
    slot = replay.size + jnp.cumsum(active) - 1
    keep = active & (slot < replay.capacity)
    index = jnp.where(keep, slot, replay.capacity)  # out of bounds: dropped
    data = jax.tree.map(
        lambda column, value: column.at[index].set(value.astype(column.dtype), mode="drop"),
        replay.data,
        items,
    )
    tree = replay.tree
    if replay.prioritized:
        tree = _set_leaves(tree, index, priorities, keep)
    return replay.replace(data=data, size=replay.size + keep.sum(dtype=jnp.int32), tree=tree)


def sample_uniform(replay: Replay, key: jax.Array, batch: int) -> jax.Array:
    """int32[batch] indices drawn uniformly from the stored transitions."""
    return sampling.below(jax.random.bits(key, (batch,)), jnp.maximum(replay.size, 1))


def sample_proportional(replay: Replay, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """Indices drawn with probability priority / total (one block of FANOUT siblings per
    level), and those probabilities."""
    leaves, total = replay.tree[0], replay.tree[-1][0]
    target = jax.random.uniform(key, (batch,)) * total
    node = jnp.zeros(batch, jnp.int32)
    for level in reversed(replay.tree[:-1]):
        children = _children(level, node)
        cumulative = children @ _UPPER  # cumulative sums as one small matrix product
        last = jnp.where(children > 0, jnp.arange(FANOUT), 0).max(-1)  # last child of positive weight
        child = jnp.minimum((cumulative <= target[:, None]).sum(-1), last)  # inverse CDF
        earlier = jnp.take_along_axis(cumulative - children, child[:, None], -1)[:, 0]
        target = jnp.maximum(target - earlier, 0.0)  # the target within the chosen child
        node = node * FANOUT + child
    index = jnp.minimum(node, jnp.maximum(replay.size - 1, 0))  # rounding at the end
    return index, leaves[index] / jnp.maximum(total, 1e-30)


def set_priorities(replay: Replay, index: jax.Array, priority: jax.Array) -> Replay:
    return replay.replace(tree=_set_leaves(replay.tree, index, priority))


def priorities(replay: Replay) -> jax.Array:
    """float32[capacity]: the leaves of the sum tree."""
    return replay.tree[0][: replay.capacity]


def gather(replay: Replay, index: jax.Array) -> Transition:
    return jax.tree.map(lambda column: column[index], replay.data)
