"""The design's evidence, not a test of this project: flashbax's prioritised buffer, the
alternative to our sum tree (``python -m experiments.bench replay`` times both), gives a new
item the running maximum priority, where the thesis stores each transition with a priority
the caller computes; that is why ``agents.replay`` keeps its own tree. It checks a property
of flashbax, and is skipped where flashbax is not installed."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

flashbax = pytest.importorskip("flashbax")


def test_flashbax_gives_a_new_item_the_running_maximum_priority():
    capacity = 64
    item = {"pos": jnp.zeros(2, jnp.int8), "action": jnp.zeros((), jnp.int8)}
    buffer = flashbax.make_prioritised_flat_buffer(
        max_length=capacity, min_length=1, sample_batch_size=4, add_sequences=False,
        add_batch_size=None, priority_exponent=1.0,
    )  # fmt: skip
    # after priorities 5 and 2 are set, a new item gets the maximum, 5 (a flat buffer's item
    # i pairs adds i and i + 1: the fifth add completes item 3)
    state = buffer.init(item)
    for i in range(4):
        state = buffer.add(state, jax.tree.map(lambda x, i=i: x + i, item))
    state = buffer.set_priorities(state, jnp.array([0, 1]), jnp.array([5.0, 2.0]))
    state = buffer.add(state, item)
    leaves = np.asarray(state.sum_tree_state.nodes)[-capacity:]
    assert leaves[3] == 5.0
