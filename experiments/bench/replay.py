"""The replay work of one DQNPR gradient step: our sum tree against flashbax's prioritised
flat buffer (when installed: ``pip install -e ".[bench]"``), and the design's evidence for
keeping our own tree: whether flashbax gives a new item the running maximum priority, where
the thesis stores each transition with a priority the caller computes."""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from agents import replay as rb
from agents.loop import Transition
from experiments.bench.harness import interleaved, median_ratio


def add_arguments(parser) -> None:
    parser.add_argument(
        "--log-capacity", type=int, default=20, help="buffer capacity 2^N per seed, N in [10, 26]"
    )


def run(args) -> dict:
    """The replay work of one DQNPR gradient step (K = 4 new transitions with their
    priorities, a 512 proportional sample, 512 priority updates), 5 seeds vmapped: our sum
    tree vs flashbax's prioritised flat buffer."""
    capacity, batch, k, n_seeds, cycles = 1 << args.log_capacity, 512, 4, 5, 200
    zeros2 = jnp.zeros((k, 2), jnp.int8)
    chunk = Transition(
        pos=zeros2, vel=zeros2, action=jnp.zeros(k, jnp.int8), noisy=jnp.zeros(k, bool), next_pos=zeros2,
        next_vel=zeros2, outcome=jnp.zeros(k, jnp.int8), region=jnp.zeros(k, jnp.int32),
    )  # fmt: skip

    def ours_cycle(replay, key):
        k_prio, k_sample, k_new = jax.random.split(key, 3)
        replay = rb.replay_add(replay, chunk, jax.random.uniform(k_prio, (k,)), jnp.ones(k, bool))
        index, _ = rb.sample_proportional(replay, jax.random.uniform(k_sample, (batch,)))
        return rb.set_priorities(replay, index, jax.random.uniform(k_new, (batch,)))

    def timed(cycle, state):
        run = jax.jit(
            lambda st, key: jax.lax.fori_loop(
                0, cycles, lambda i, st: jax.vmap(cycle)(st, jax.random.split(jax.random.fold_in(key, i), n_seeds)), st
            )
        )  # fmt: skip
        holder = {"state": jax.block_until_ready(run(state, jax.random.key(0)))}

        def once():
            start = time.perf_counter()
            holder["state"] = jax.block_until_ready(run(holder["state"], jax.random.key(1)))
            return (time.perf_counter() - start) / cycles

        return once

    seeds = lambda init: jax.vmap(lambda _: init())(jnp.arange(n_seeds))
    fns = {"ours": timed(ours_cycle, seeds(lambda: rb.replay_init(capacity, prioritized=True)))}
    result = {"capacity": capacity, "seeds": n_seeds, "new_per_cycle": k, "batch": batch}
    try:
        import flashbax
    except ImportError:
        result["flashbax"] = "not installed (pip install flashbax to compare)"
    else:
        item = {name: x[0] for name, x in vars(chunk).items()}
        buffer = flashbax.make_prioritised_flat_buffer(
            max_length=capacity, min_length=1, sample_batch_size=batch, add_sequences=False,
            add_batch_size=None, priority_exponent=1.0,
        )  # fmt: skip

        def flashbax_cycle(state, key, thesis_priorities):
            k_prio, k_sample, k_new = jax.random.split(key, 3)
            for _ in range(k):
                state = buffer.add(state, item)
            if thesis_priorities:  # the thesis gives each new transition its own priority:
                # a second write of k leaves (the newest slots; the cost does not depend on which)
                new = (state.current_index - 1 - jnp.arange(k)) % capacity
                state = buffer.set_priorities(state, new, jax.random.uniform(k_prio, (k,)))
            sample = buffer.sample(state, k_sample)
            return buffer.set_priorities(state, sample.indices, jax.random.uniform(k_new, (batch,)))

        result["flashbax_new_item_gets_the_max_priority"] = _new_item_priority(flashbax) == 5.0
        init = seeds(lambda: buffer.init(item))
        fns["flashbax"] = timed(lambda st, key: flashbax_cycle(st, key, False), init)
        fns["flashbax_own_priorities"] = timed(lambda st, key: flashbax_cycle(st, key, True), init)
    times = interleaved(fns, args.repeats)
    for name in fns:
        result[f"{name}_seconds_per_cycle"] = statistics.median(times[name])
        if name != "ours":
            result[f"ratio_{name}_to_ours"] = median_ratio(times, name, "ours")
    result["times"] = times
    return result


def _new_item_priority(flashbax) -> float:
    """The priority flashbax gives a new item after priorities 5 and 2 were set (a flat
    buffer's item i pairs adds i and i + 1: the fifth add completes item 3)."""
    capacity = 64
    item = {"pos": jnp.zeros(2, jnp.int8), "action": jnp.zeros((), jnp.int8)}
    buffer = flashbax.make_prioritised_flat_buffer(
        max_length=capacity, min_length=1, sample_batch_size=4, add_sequences=False,
        add_batch_size=None, priority_exponent=1.0,
    )  # fmt: skip
    state = buffer.init(item)
    for i in range(4):
        state = buffer.add(state, jax.tree.map(lambda x, i=i: x + i, item))
    state = buffer.set_priorities(state, jnp.array([0, 1]), jnp.array([5.0, 2.0]))
    state = buffer.add(state, item)
    return float(np.asarray(state.sum_tree_state.nodes)[-capacity:][3])
