"""Speed measurements against racetrackgym or the bare cost of the work, in one run.

``python -m experiments.bench env|dsmc|train|esr [--out DIR]`` prints the figures and their
ratios and writes them as JSON (``DIR/bench-NAME.json``). Times are medians of repeats:
the machines are shared and noisy. Not a test: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from racetrack_jax import EnvParams, Racetrack, load_track


def median_time(fn: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` (which must block until its work is done)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def reference_env(map_name: str, noise_prob: float):
    """racetrackgym's own simulator (its noise on when noise_prob > 0)."""
    from racetrackgym.argument_parser import RacetrackParser
    from racetrackgym.environment import Environment

    args = [map_name] + (["-n", "-np", str(noise_prob)] if noise_prob > 0 else [])
    return Environment(RacetrackParser().parse_args(args))


def reference_steps_per_second(map_name: str, noise_prob: float, seconds: float, max_steps: int) -> float:
    """racetrackgym stepped one state at a time with random actions; restarts when done."""
    env = reference_env(map_name, noise_prob)
    rng = np.random.default_rng(0)
    env.reset()
    steps, t, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, done = env.step(int(rng.integers(9)))
        steps, t = steps + 1, t + 1
        if done or t >= max_steps:
            env.reset()
            t = 0
    return steps / (time.perf_counter() - start)


def bench_env(args) -> dict:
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


def bench_dsmc(args) -> dict:
    """One policy from every free cell of the map, 738 runs each (eps = kappa = 0.05), vs
    racetrackgym stepping the same policy on a timed random sample of cells, extrapolated."""
    import dsmc

    env = Racetrack(load_track(args.map))
    params = EnvParams(noise_prob=args.noise)
    start = time.perf_counter()
    space = dsmc.state_space(env)
    space_seconds = time.perf_counter() - start
    best = dsmc.optimal(env, params)  # the policy: optimal return, a non-trivial GRP map
    policy = best.policy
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
            _, _, done = ref.step(lookup[state])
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


def bench_train(args) -> dict:
    """(a) bare DQN gradient step, (b) full loop per gradient step, (c) the same with 5
    seeds vmapped, per seed, (d) PPO environment steps per second."""
    from agents import replay as rb
    from agents.dqn import DQN, DQNConfig
    from agents.ppo import PPO, PPOConfig
    from dsmc.training import Trainer, default_starts

    env = Racetrack(load_track(args.map))
    params = EnvParams(noise_prob=args.noise)
    config = DQNConfig(capacity=1 << 20)
    learner = DQN(env, params, config, total_episodes=100_000)

    # (a) forward and backward of the Q-network on a 512 batch plus the Adam step
    state = learner.init(jax.random.key(0))
    batch = config.batch_size
    obs = jax.random.normal(jax.random.key(1), (batch, 15))
    action = jax.random.randint(jax.random.key(2), (batch,), 0, 9)
    target = jax.random.normal(jax.random.key(3), (batch,))

    @jax.jit
    def bare_steps(params, opt_state):
        def one(carry, _):
            params, opt_state = carry

            def loss(p):
                q = jnp.take_along_axis(learner.q_values(p, obs), action[:, None], -1)[:, 0]
                return jnp.mean((target - q) ** 2)

            grads = jax.grad(loss)(params)
            updates, opt_state = learner.optimizer.update(grads, opt_state, params)
            return (jax.tree.map(jnp.add, params, updates), opt_state), None

        return jax.lax.scan(one, (params, opt_state), None, length=args.updates)[0]

    jax.block_until_ready(bare_steps(state.params, state.opt_state))
    bare, _ = median_time(
        lambda: jax.block_until_ready(bare_steps(state.params, state.opt_state)), args.repeats
    )
    bare_per_update = bare / args.updates

    # (b), (c): the whole loop, warmed up so the buffer holds batches, per gradient step
    def loop_cost(n_seeds, learner):
        trainer = Trainer(env, params, learner)
        carry = trainer.init(jax.random.key(4), n_seeds, default_starts(env, params))
        block = jax.jit(trainer.block, static_argnums=1)
        carry, _ = jax.block_until_ready(block(carry, args.block_episodes))  # compile, fill
        holder = {"carry": carry}

        def once():
            before = int(holder["carry"].step)
            holder["carry"], _ = jax.block_until_ready(block(holder["carry"], args.block_episodes))
            holder["steps"] = int(holder["carry"].step) - before

        seconds, _ = median_time(once, args.repeats)
        return seconds, holder["steps"]

    one_seconds, one_steps = loop_cost(1, learner)
    five_seconds, five_steps = loop_cost(5, learner)
    loop_per_update = one_seconds / (one_steps / config.update_every)
    five_per_update_per_seed = five_seconds / (five_steps / config.update_every) / 5
    ppo = PPO(env, params, PPOConfig(), total_episodes=100_000)
    ppo_seconds, ppo_steps = loop_cost(1, ppo)
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "replay_bytes_per_transition": sum(
            x.dtype.itemsize * int(np.prod(x.shape[1:]))
            for x in jax.tree.leaves(rb.replay_init(1, learner.state_dtype).data)
        ),
        "bare_gradient_step_seconds": bare_per_update,
        "loop_seconds_per_gradient_step_1_seed": loop_per_update,
        "loop_seconds_per_gradient_step_per_seed_5_seeds": five_per_update_per_seed,
        "ratio_loop_to_bare": loop_per_update / bare_per_update,
        "ratio_5_seeds_per_seed_to_1_seed": five_per_update_per_seed / loop_per_update,
        "ppo_env_steps_per_second_1_seed": ppo_steps / ppo_seconds,
    }


def bench_esr(args) -> dict:
    """The same episodes with plain DQN and with EIDP (GRP, random strategy, single cell),
    with the statistical and with the exact engine: ESR's extra cost over the plain run."""
    from agents.dqn import DQNConfig
    from dsmc.esr import Run, RunConfig
    from dsmc.stages import StageConfig

    episodes, interval = args.episodes, 100
    stage_kw = {"W": args.w, "L": interval, "U": args.u}

    def timed(stage):
        config = RunConfig(
            map=args.map, noise=args.noise, episodes=episodes, seeds=args.seeds, stage=stage,
            dqn=DQNConfig(capacity=min(1 << 20, episodes * 100)), snapshot_every=interval,
        )  # fmt: skip
        run = Run(config)
        plan = run.plan()

        def once():
            carry = run.init(jax.random.key(0))
            for step in plan:
                carry, _, _ = run.call(carry, step)
            jax.block_until_ready(carry.step)

        once()  # compile every call of the plan
        return median_time(once, args.repeats)[0]

    plain = timed(StageConfig(**stage_kw))
    smc = timed(StageConfig(method="eidp", strategy="random", limit="single", **stage_kw))
    exact = timed(
        StageConfig(method="eidp", strategy="random", limit="single", evaluation="exact", **stage_kw)
    )
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "episodes": episodes,
        "seeds": args.seeds,
        "W_L_U": [args.w, interval, args.u],
        "plain_dqn_seconds": plain,
        "eidp_smc_seconds": smc,
        "eidp_exact_seconds": exact,
        "extra_cost_smc": smc / plain - 1,
        "extra_cost_exact": exact / plain - 1,
    }


BENCHES = {"env": bench_env, "dsmc": bench_dsmc, "train": bench_train, "esr": bench_esr}


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__)
    parser.add_argument("name", choices=sorted(BENCHES), help="which measurement to run")
    parser.add_argument("--out", type=Path, default=Path("bench-results"), help="folder for the JSON results")
    parser.add_argument("--map", default="maze", help="racetrackgym map name (default maze)")
    parser.add_argument("--noise", type=float, default=0.25, help="noise probability (default 0.25)")
    parser.add_argument("--batch", type=int, default=65_536, help="env: episodes stepped at once")
    parser.add_argument("--horizon", type=int, default=100, help="env: steps per jitted block")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats; the median is reported")
    parser.add_argument(
        "--updates", type=int, default=200, help="train: gradient steps in the bare-cost scan"
    )
    parser.add_argument("--block-episodes", type=int, default=50, help="train: episodes per timed block")
    parser.add_argument(
        "--episodes", type=int, default=5000, help="esr: episodes per run (a multiple of 100)"
    )
    parser.add_argument("--w", type=int, default=1000, help="esr: W, pre-training episodes")
    parser.add_argument("--u", type=int, default=2000, help="esr: U, episodes between pseudo selections")
    parser.add_argument("--seeds", type=int, default=1, help="esr: seeds per run")
    parser.add_argument(
        "--seconds", type=float, default=5.0, help="time given to the reference implementation"
    )
    args = parser.parse_args(argv)
    for name in ("batch", "horizon", "repeats", "updates", "block_episodes", "episodes", "u", "seeds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.w < 0:
        parser.error("--w must be non-negative")
    if not 0.0 <= args.noise <= 1.0:
        parser.error("--noise must lie in [0, 1]")
    if args.seconds <= 0:
        parser.error("--seconds must be positive")
    return args


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    result = BENCHES[args.name](args)
    result["machine"] = {
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "jax": jax.__version__,
    }
    for key, value in result.items():
        if not isinstance(value, list | dict):
            print(f"{key:>32}: {value:,.4g}" if isinstance(value, float) else f"{key:>32}: {value}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"bench-{args.name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
