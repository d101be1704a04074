"""DSMC's batched statistical evaluation of one policy from every free cell (and the exact
and optimal engines) against racetrackgym stepping the same policy, extrapolated."""

from __future__ import annotations

import time

import jax
import numpy as np

import dsmc
from experiments.bench.harness import median_time, reference_env
from racetrack_jax import NOOP_ACTION, EnvParams, Racetrack, load_track


def add_arguments(parser) -> None:
    pass


def run(args) -> dict:
    """One policy from every free cell of the map, 738 runs each (eps = kappa = 0.05), vs
    racetrackgym stepping the same policy on a timed random sample of cells, extrapolated."""
    env = Racetrack(load_track(args.map))
    params = EnvParams(noise_prob=args.noise)
    start = time.perf_counter()
    space = dsmc.state_space(env)
    space_seconds = time.perf_counter() - start
    best = dsmc.optimal(env, params)  # the policy: optimal return, a non-trivial GRP map
    policy = best.return_policy
    pos, vel = dsmc.free_states(env)
    runs = dsmc.sample_size(0.05, 0.05)
    keys = iter(jax.random.split(jax.random.key(0), args.repeats + 1))
    evaluate = lambda: jax.block_until_ready(
        dsmc.evaluate(env, params, policy, pos, vel, next(keys), runs=runs).grp
    )
    evaluate()  # compile
    ours, ours_times = median_time(evaluate, args.repeats)
    exact = lambda: jax.block_until_ready(dsmc.exact(env, params, policy).grp)
    exact()  # compile
    exact_seconds, exact_times = median_time(exact, args.repeats)
    optimal_seconds, _ = median_time(lambda: jax.block_until_ready(dsmc.optimal(env, params).grp), 3)

    lookup = space.action_dict(policy.actions)
    ref = reference_env(args.map, args.noise)
    rng = np.random.default_rng(0)
    episodes, steps, begin = 0, 0, time.perf_counter()
    while time.perf_counter() - begin < args.seconds:
        cell = pos[rng.integers(len(pos))]
        ref.reset_to_state(cell, np.zeros(2, np.int32))
        for _ in range(params.max_steps):
            state = (tuple(int(x) for x in ref.position), tuple(int(x) for x in ref.velocity))
            action = lookup[state]
            if action == NOOP_ACTION and state[1] == (0, 0):
                break  # a standstill, which our engine ends at once too (dsmc.smc.rollout_sums)
            _, _, done = ref.step(action)
            steps += 1
            if done:
                break
        episodes += 1
    ref_per_episode = (time.perf_counter() - begin) / episodes
    ref_total = ref_per_episode * len(pos) * runs
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "start_states": len(pos),
        "runs_per_state": runs,
        "jax_evaluate_seconds": ours,
        "jax_evaluate_times": ours_times,
        "racetrackgym_sampled_episodes": episodes,
        "racetrackgym_steps_per_second": steps / (ref_per_episode * episodes),
        "racetrackgym_extrapolated_seconds": ref_total,
        "ratio": ref_total / ours,
        "reachable_states": space.size,
        "state_space_build_seconds_once": space_seconds,
        "exact_seconds": exact_seconds,
        "exact_times": exact_times,
        "optimal_seconds": optimal_seconds,
        "policy_initial_grp_exact": float(
            np.mean(dsmc.exact(env, params, policy).grp_at(*dsmc.start_states(env)))
        ),
        "optimal_initial_grp": float(np.mean(best.grp_at(*dsmc.start_states(env)))),
    }
