"""Replay memory for one agent (vmap it over seeds): a FIFO ring of compact transitions
and, when prioritized, a sum tree over its slots.

A transition is stored as one row (pos, vel, action, outcome with the noise bit): the
next state is a function of those (``Racetrack.next_state``) and the observations are
rebuilt by table lookup when sampled (``Racetrack.observation``), so a transition takes 6
bytes with int8 states (maps up to 127 cells a side), 12 with int16, plus 4 for its leaf in
the sum tree and ~0.6 for the inner nodes when prioritized. ``bytes_per_transition`` says
it. One row rather than a column per field: a minibatch is one gather (one cache line per
transition) and a chunk one scatter.

The buffer is a ring: once full, each new transition overwrites the oldest one (and its
leaf in the sum tree), so the buffer always holds the newest ``capacity`` transitions.

The sum tree is our own (about 60 lines), with fan-out 8: a million leaves need 7 levels
instead of 20, each level reads one block of 8 siblings, and the inner nodes take 1/7 of
the leaves' memory instead of as much again. Every inner node is recomputed from its
children on each write: the totals cannot drift.
Why not flashbax's prioritised flat buffer (``python -m experiments.bench replay`` times
both; docs/measurements.md): it is correct by its own rule (a new item gets the running
maximum priority, as ``experiments.bench replay`` checks), but the thesis stores each new transition with a priority the caller computes (the TD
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
from agents.loop import Transition
from racetrack_jax import Racetrack

NOISE_BIT = 8  # stored outcome code: outcome | NOISE_BIT when the noise replaced the action


# the columns of a stored row: what a transition needs to be rebuilt
POS, VEL, ACTION, CODE = slice(0, 2), slice(2, 4), 4, 5  # CODE: outcome | NOISE_BIT if noisy
ROW = 6


FANOUT = 8  # children per node of the sum tree (the fastest of 4, 8, 16, 32: docs/measurements.md)
_UPPER = np.triu(np.ones((FANOUT, FANOUT), np.float32))  # x @ _UPPER: cumulative sums of x


@struct.dataclass
class Replay:
    rows: jax.Array  # int8 / int16 [capacity, ROW]
    size: jax.Array  # int32: transitions held (at most capacity)
    cursor: jax.Array  # int32: the slot the next transition goes to (the oldest once full)
    tree: tuple[jax.Array, ...]  # sum tree levels, leaves first, root [1] last; () if uniform

    @property
    def capacity(self) -> int:
        return self.rows.shape[-2]

    @property
    def prioritized(self) -> bool:
        return len(self.tree) > 0


def bytes_per_transition(state_dtype=jnp.int8, prioritized: bool = False) -> float:
    """Memory of one slot: its row, plus its sum-tree leaf and share of inner nodes."""
    row = ROW * jnp.dtype(state_dtype).itemsize
    return row + (4 * (1 + 1 / (FANOUT - 1)) if prioritized else 0)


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
    rows = jnp.zeros((capacity, ROW), state_dtype)
    tree = tuple(jnp.zeros(n, jnp.float32) for n in _level_sizes(capacity)) if prioritized else ()
    return Replay(rows=rows, size=jnp.int32(0), cursor=jnp.int32(0), tree=tree)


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


def _inner_levels(leaves: jax.Array, capacity: int) -> tuple[jax.Array, ...]:
    """The whole tree rebuilt from its leaves (after a checkpoint that kept only them)."""
    levels = [leaves]
    for n in _level_sizes(capacity)[1:]:
        sums = levels[-1].reshape(-1, FANOUT).sum(-1)
        levels.append(jnp.zeros(n, jnp.float32).at[: sums.shape[0]].set(sums))
    return tuple(levels)


def replay_add(replay: Replay, items: Transition, priorities: jax.Array, active: jax.Array) -> Replay:
    """Write the ``active`` ones of k transitions (leading axis k, k <= capacity) with their
    priorities (ignored when uniform) at the cursor, overwriting the oldest once the buffer
    is full: one scatter for a whole chunk of environment steps."""
    active = jnp.asarray(active, bool)
    slot = (replay.cursor + jnp.cumsum(active) - 1) % replay.capacity
    index = jnp.where(active, slot, replay.capacity)  # out of bounds: dropped
    code = items.outcome.astype(jnp.int32) | jnp.where(items.noisy, NOISE_BIT, 0)
    new = jnp.concatenate([items.pos, items.vel, items.action[:, None], code[:, None]], -1)
    rows = replay.rows.at[index].set(new.astype(replay.rows.dtype), mode="drop")
    tree = replay.tree
    if replay.prioritized:
        tree = _set_leaves(tree, index, priorities, active)
    added = active.sum(dtype=jnp.int32)
    return replay.replace(
        rows=rows,
        size=jnp.minimum(replay.size + added, replay.capacity),
        cursor=(replay.cursor + added) % replay.capacity,
        tree=tree,
    )


def sample_uniform(replay: Replay, bits: jax.Array) -> jax.Array:
    """int32 indices drawn uniformly from the stored transitions, one per uint32 word."""
    return sampling.below(bits, jnp.maximum(replay.size, 1))


def sample_proportional(replay: Replay, u: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Indices drawn with probability priority / total (one block of FANOUT siblings per
    level), one per uniform u in [0, 1), and those probabilities."""
    leaves, total = replay.tree[0], replay.tree[-1][0]
    target = u * total
    node = jnp.zeros(u.shape[0], jnp.int32)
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


def newest(replay: Replay, env: Racetrack, back: int = 0) -> Transition:
    """The transition stored ``back`` writes before the last one."""
    return gather(replay, env, (replay.cursor - 1 - back) % replay.capacity)


def gather_run(replay: Replay, env: Racetrack, index: jax.Array, n: int) -> tuple[Transition, jax.Array]:
    """The transitions written at ``index`` and the n - 1 writes after it ([..., n] leaves,
    ring order), and bool[..., n]: whether each was written after ``index``'s (one past the
    newest has not been). Consecutive writes of one seed are consecutive steps of its
    episodes (n-step targets read them so); where an episode ends is the caller's to find."""
    offsets = jnp.arange(n, dtype=jnp.int32)
    newer = (replay.cursor - 1 - index) % replay.capacity  # writes after index's
    written = offsets <= newer[..., None]
    return gather(replay, env, (index[..., None] + offsets) % replay.capacity), written


def gather(replay: Replay, env: Racetrack, index: jax.Array) -> Transition:
    """The transitions at ``index``, with their next states rebuilt (region: None)."""
    row = replay.rows[index].astype(jnp.int32)
    pos, vel, action, code = row[..., POS], row[..., VEL], row[..., ACTION], row[..., CODE]
    noisy = (code & NOISE_BIT) != 0
    next_pos, next_vel = env.next_state(pos, vel, action, noisy)
    return Transition(
        pos=pos,
        vel=vel,
        action=action,
        noisy=noisy,
        next_pos=next_pos,
        next_vel=next_vel,
        outcome=code & ~NOISE_BIT,
        region=None,
    )


# --- checkpoints: only the filled part of a buffer is saved ------------------------------
def _is_replay(x) -> bool:
    return isinstance(x, Replay)


def pack(tree):
    """``tree`` with every Replay cut to its filled slots (the most any seed holds) and its
    sum tree to the leaves: what a checkpoint needs to store."""

    def cut(replay: Replay):
        axis = replay.size.ndim  # 1 under the seed axis
        n = int(np.max(np.asarray(replay.size), initial=0))
        take = lambda x: jax.lax.slice_in_dim(x, 0, n, axis=axis)
        return replay.replace(rows=take(replay.rows), tree=tuple(take(x) for x in replay.tree[:1]))

    return jax.tree.map(lambda x: cut(x) if _is_replay(x) else x, tree, is_leaf=_is_replay)


def unpack(packed, like):
    """The inverse of ``pack``: the buffers of ``packed`` padded back to the shapes of
    ``like`` and their sum trees rebuilt. Raises ValueError when they do not fit."""

    def grow(small: Replay, full: Replay):
        axis = full.size.ndim
        if len(small.tree) != min(len(full.tree), 1):
            raise ValueError("a stored replay buffer does not match this run's (prioritized or not)")

        def pad(x, ref):
            if x.ndim != ref.ndim or x.shape[axis] > ref.shape[axis]:
                raise ValueError(f"a stored replay array of shape {x.shape} does not fit {ref.shape}")
            widths = [(0, 0)] * x.ndim
            widths[axis] = (0, ref.shape[axis] - x.shape[axis])
            return jnp.pad(jnp.asarray(x, ref.dtype), widths)

        rows = pad(small.rows, full.rows)
        tree = ()
        if full.prioritized:
            leaves = pad(small.tree[0], full.tree[0])
            rebuild = lambda x: _inner_levels(x, full.capacity)
            tree = jax.vmap(rebuild)(leaves) if axis else rebuild(leaves)
        return full.replace(rows=rows, size=small.size, cursor=small.cursor, tree=tree)

    return jax.tree.map(lambda s, f: grow(s, f) if _is_replay(f) else s, packed, like, is_leaf=_is_replay)
