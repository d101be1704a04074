"""Replay memory for one agent (vmap it over seeds): compact transitions and a sum tree.

States are stored as small integers (position, velocity) and turned back into the 15
observation features by table lookup when sampled (``Racetrack.observation``). A
transition takes 4 x 2 state entries + action + outcome + start region (int32) bytes:
14 bytes with int8 states (maps up to 127 cells a side), 22 with int16, plus 4 for the
leaf of the sum tree and 4 more for its inner nodes when prioritized.

The sum tree is our own (about 40 lines). flashbax 0.1.3's prioritised flat buffer was
checked: it is correct by its own rule (a new item gets the running maximum priority), but
the thesis stores each new transition with a priority the caller computes (the TD error for
DQNPR, the start region's evaluation for EPR), which would cost a second priority write per
step; its flat buffer pairs consecutive adds into transitions (our start-anywhere episodes
need explicit next states); and under vmap over 5 seeds on this 2-core CPU the replay work
of one gradient step (4 adds, a 512 sample, 512 priority updates) took 2.25 ms with flashbax
against 1.45 ms with this tree.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    pos: jax.Array  # int[2]
    vel: jax.Array
    action: jax.Array  # int32
    next_pos: jax.Array
    next_vel: jax.Array
    outcome: jax.Array  # env outcome after the step (0 running, 1 goal, 2 crash, 3 cap)
    region: jax.Array  # start region of the episode (caller's label)


@struct.dataclass
class Replay:
    data: Transition  # arrays with a leading capacity axis
    size: jax.Array  # int32: transitions stored (the buffer never wraps)
    tree: jax.Array  # float32[2 * capacity]: sum tree, root at 1, leaves at capacity..; [1] if uniform

    @property
    def capacity(self) -> int:
        return self.data.action.shape[0]

    @property
    def prioritized(self) -> bool:
        return self.tree.shape[0] > 1


def replay_init(capacity: int, state_dtype=jnp.int8, prioritized: bool = False) -> Replay:
    """An empty buffer; with ``prioritized`` the capacity is rounded up to a power of 2."""
    if capacity < 1:
        raise ValueError(f"capacity must be positive, got {capacity}")
    if prioritized:
        capacity = 1 << (capacity - 1).bit_length()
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
    tree = jnp.zeros(2 * capacity if prioritized else 1, jnp.float32)
    return Replay(data=data, size=jnp.int32(0), tree=tree)


def _set_leaves(tree: jax.Array, leaves: jax.Array, values: jax.Array) -> jax.Array:
    """Set leaves (indices into the data) and recompute their ancestors from their
    children, level by level: exact sums, no drift, duplicates in ``leaves`` harmless."""
    capacity = tree.shape[0] // 2
    node = leaves + capacity
    tree = tree.at[node].set(values)
    for _ in range(capacity.bit_length() - 1):
        node = node // 2
        tree = tree.at[node].set(tree[2 * node] + tree[2 * node + 1])
    return tree


def replay_add(replay: Replay, item: Transition, priority: jax.Array, active: jax.Array = True) -> Replay:
    """Append one transition with ``priority`` (ignored when uniform); no-op if not active.
    A full buffer drops new transitions (size it from the run: episodes x max_steps)."""
    active = jnp.asarray(active) & (replay.size < replay.capacity)
    index = jnp.minimum(replay.size, replay.capacity - 1)
    data = jax.tree.map(
        lambda column, value: column.at[index].set(
            jnp.where(active, value.astype(column.dtype), column[index])
        ),
        replay.data,
        item,
    )
    tree = replay.tree
    if replay.prioritized:
        tree = _set_leaves(
            tree, index[None], jnp.where(active, priority, tree[index + replay.capacity])[None]
        )
    return replay.replace(data=data, size=replay.size + active.astype(jnp.int32), tree=tree)


def sample_uniform(replay: Replay, key: jax.Array, batch: int) -> jax.Array:
    """int32[batch] indices drawn uniformly from the stored transitions."""
    return jax.random.randint(key, (batch,), 0, jnp.maximum(replay.size, 1))


def sample_proportional(replay: Replay, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """Indices drawn with probability priority / total (O(log N) each), and those probabilities."""
    capacity = replay.capacity
    total = replay.tree[1]
    target = jax.random.uniform(key, (batch,)) * total
    node = jnp.ones(batch, jnp.int32)
    for _ in range(capacity.bit_length() - 1):
        left = replay.tree[2 * node]
        go_right = target >= left
        target = jnp.where(go_right, target - left, target)
        node = 2 * node + go_right
    index = jnp.minimum(node - capacity, jnp.maximum(replay.size - 1, 0))  # rounding at the end
    return index, replay.tree[index + capacity] / jnp.maximum(total, 1e-30)


def set_priorities(replay: Replay, index: jax.Array, priority: jax.Array) -> Replay:
    return replay.replace(tree=_set_leaves(replay.tree, index, priority))


def priorities(replay: Replay) -> jax.Array:
    """float32[capacity]: the leaves of the sum tree."""
    return replay.tree[replay.capacity :]


def gather(replay: Replay, index: jax.Array) -> Transition:
    return jax.tree.map(lambda column: column[index], replay.data)
