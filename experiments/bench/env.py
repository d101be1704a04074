"""Environment steps per second: 65,536 vmapped episodes with random actions, restarting
in place, against racetrackgym stepping one state at a time."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from experiments.bench.harness import median_time, reference_steps_per_second
from racetrack_jax import EnvParams, Racetrack, load_track


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=int, default=65_536, help="episodes stepped at once")
    parser.add_argument("--horizon", type=int, default=100, help="steps per jitted block")


def run(args) -> dict:
    """65,536 vmapped episodes, random actions, restarts in place, vs racetrackgym."""
    env = Racetrack(load_track(args.map))
    params = EnvParams(noise_prob=args.noise)
    batch, horizon = args.batch, args.horizon

    def block(state, key):
        def body(carry, key):
            state, checksum = carry
            k_act, k_noise, k_reset = jax.random.split(key, 3)
            actions = jnp.floor(jax.random.uniform(k_act, (batch,)) * 9).astype(jnp.int32)
            noisy = env.sample_noise(k_noise, params, (batch,))
            obs, state, _, done, _ = env.step_with_noise(state, actions, noisy, params)
            _, fresh = env.reset_to(
                env.sample_start_pos(k_reset, params, (batch,)), jnp.zeros((batch, 2), jnp.int32)
            )
            state = jax.tree.map(
                lambda f, s: jnp.where(done.reshape((-1,) + (1,) * (s.ndim - 1)), f, s), fresh, state
            )
            # every slot steps a live episode each step; the checksum keeps the observations alive
            return (state, checksum + obs.sum()), done.sum()

        return jax.lax.scan(body, (state, jnp.float32(0)), jax.random.split(key, horizon))

    run = jax.jit(block)
    _, state = env.reset_to(
        env.sample_start_pos(jax.random.key(0), params, (batch,)), jnp.zeros((batch, 2), jnp.int32)
    )
    carry, _ = jax.block_until_ready(run(state, jax.random.key(1)))  # compile
    keys = iter(jax.random.split(jax.random.key(2), args.repeats))
    holder = {"carry": carry}

    def once():
        holder["carry"], ended = jax.block_until_ready(run(holder["carry"][0], next(keys)))
        holder["ended"] = int(ended.sum())

    seconds, times = median_time(once, args.repeats)
    ours = batch * horizon / seconds
    ref = reference_steps_per_second(args.map, args.noise, args.seconds, max_steps=params.max_steps)
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "batch": batch,
        "steps_per_block": horizon,
        "jax_steps_per_second": ours,
        "jax_block_seconds": times,
        "episodes_ended_last_block": holder["ended"],
        "racetrackgym_steps_per_second": ref,
        "ratio": ours / ref,
    }
