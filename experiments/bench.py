"""Speed measurements against racetrackgym or the bare cost of the work, in one run.

``python -m experiments.bench env|dsmc|train|replay|esr [--out DIR]`` prints the figures and their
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
import optax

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


def interleaved(fns: dict[str, Callable[[], float]], repeats: int) -> dict[str, list[float]]:
    """Each ``fn()`` returns the seconds of its work; the fns run in turn, ``repeats``
    rounds, so that the ratios of one round share the machine's load of that moment."""
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name].append(fn())
    return times


def median_ratio(times: dict[str, list[float]], top: str, bottom: str) -> float:
    """The median over rounds of top / bottom (per-round ratios, see ``interleaved``)."""
    return statistics.median(t / b for t, b in zip(times[top], times[bottom], strict=True))


def bench_train(args) -> dict:
    """Seconds per DQN gradient step: (a) the bare step, (a5) the bare step with 5 seeds
    vmapped, per seed (the floor for (c)), (at) the bare step plus the target network's
    forward pass and soft update (Algorithm 2 lines 11-14 without any data handling),
    (b) the full loop, (c) the loop with 5 seeds vmapped, per seed; (d) PPO environment
    steps per second. Interleaved rounds."""
    from agents import replay as rb
    from agents.dqn import DQN, DQNConfig
    from agents.ppo import PPO, PPOConfig
    from dsmc.training import Trainer, default_starts

    env = Racetrack(load_track(args.map))
    params = EnvParams(noise_prob=args.noise)
    config = DQNConfig(capacity=1 << 20)
    learner = DQN(env, params, config, total_episodes=100_000)
    batch, n_seeds = config.batch_size, 5

    # (a) forward and backward of the Q-network on a 512 batch plus the Adam step
    obs = jax.random.normal(jax.random.key(1), (batch, 15))
    next_obs = jax.random.normal(jax.random.key(5), (batch, 15))
    action = jax.random.randint(jax.random.key(2), (batch,), 0, 9)
    reward = jax.random.normal(jax.random.key(3), (batch,))

    def bare_step(params, target_params, opt_state, with_target=False):
        target = reward
        if with_target:
            target = reward + config.gamma * learner.q_values(target_params, next_obs).max(-1)

        def loss(p):
            q = jnp.take_along_axis(learner.q_values(p, obs), action[:, None], -1)[:, 0]
            return jnp.mean((target - q) ** 2)

        updates, opt_state = learner.optimizer.update(jax.grad(loss)(params), opt_state, params)
        params = jax.tree.map(jnp.add, params, updates)
        if with_target:
            target_params = optax.incremental_update(params, target_params, config.tau)
        return params, target_params, opt_state

    def bare_cost(seeds, with_target=False):
        step = lambda *c: bare_step(*c, with_target=with_target)
        step = step if seeds is None else jax.vmap(step)
        run = jax.jit(
            lambda po: jax.lax.scan(lambda c, _: (step(*c), None), po, None, length=args.updates)[0]
        )
        states = [learner.init(jax.random.key(i)) for i in range(seeds or 1)]
        po = [(st.params, st.target_params, st.opt_state) for st in states]
        po = po[0] if seeds is None else jax.tree.map(lambda *x: jnp.stack(x), *po)
        jax.block_until_ready(run(po))

        def once():
            start = time.perf_counter()
            jax.block_until_ready(run(po))
            return (time.perf_counter() - start) / args.updates / (seeds or 1)

        return once

    # (b), (c), (d): the whole loop, warmed up so the buffer holds batches; the carry is
    # donated, as in real runs. Seconds per gradient step (per seed), environment steps.
    def loop_cost(seeds, learner, per="update"):
        trainer = Trainer(env, params, learner)
        block = jax.jit(trainer.block, static_argnums=1, donate_argnums=0)
        holder = {"carry": trainer.init(jax.random.key(4), seeds, default_starts(env, params))}
        holder["carry"], _ = jax.block_until_ready(block(holder["carry"], args.block_episodes))

        def once():
            before, start = int(holder["carry"].step), time.perf_counter()
            holder["carry"], _ = jax.block_until_ready(block(holder["carry"], args.block_episodes))
            seconds, steps = time.perf_counter() - start, int(holder["carry"].step) - before
            if per == "step":
                return seconds / steps
            return seconds / (steps / learner.update_every) / seeds

        return once

    ppo = PPO(env, params, PPOConfig(), total_episodes=100_000)
    times = interleaved(
        {
            "a": bare_cost(None),
            "a5": bare_cost(n_seeds),
            "at": bare_cost(None, with_target=True),
            "b": loop_cost(1, learner),
            "c": loop_cost(n_seeds, learner),
            "ppo_step": loop_cost(1, ppo, per="step"),
        },
        args.repeats,
    )
    med = {name: statistics.median(t) for name, t in times.items()}
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "replay_bytes_per_transition": sum(
            x.dtype.itemsize * int(np.prod(x.shape[1:]))
            for x in jax.tree.leaves(rb.replay_init(1, learner.state_dtype).data)
        ),
        "a_bare_gradient_step_seconds": med["a"],
        "a5_bare_gradient_step_per_seed_5_seeds": med["a5"],
        "at_gradient_step_with_target_network_seconds": med["at"],
        "b_loop_seconds_per_gradient_step": med["b"],
        "c_loop_seconds_per_gradient_step_per_seed_5_seeds": med["c"],
        "ratio_b_to_a": median_ratio(times, "b", "a"),
        "ratio_c_to_b": median_ratio(times, "c", "b"),
        "ratio_a5_to_a": median_ratio(times, "a5", "a"),
        "ratio_c_to_a5": median_ratio(times, "c", "a5"),
        "ratio_at_to_a": median_ratio(times, "at", "a"),
        "ratio_b_to_at": median_ratio(times, "b", "at"),
        "d_ppo_env_steps_per_second": 1 / med["ppo_step"],
        "times": times,
    }


def bench_replay(args) -> dict:
    """The replay work of one DQNPR gradient step (K = 4 new transitions with their
    priorities, a 512 proportional sample, 512 priority updates), 5 seeds vmapped: our sum
    tree vs flashbax's prioritised flat buffer, which also gets a correctness check (a new
    item must get the running maximum priority)."""
    from agents import replay as rb

    capacity, batch, k, n_seeds, cycles = 1 << args.log_capacity, 512, 4, 5, 200
    zeros2 = jnp.zeros((k, 2), jnp.int8)
    chunk = rb.Transition(
        pos=zeros2, vel=zeros2, action=jnp.zeros(k, jnp.int8), noisy=jnp.zeros(k, bool), next_pos=zeros2,
        next_vel=zeros2, outcome=jnp.zeros(k, jnp.int8), region=jnp.zeros(k, jnp.int32),
    )  # fmt: skip

    def ours_cycle(replay, key):
        k_prio, k_sample, k_new = jax.random.split(key, 3)
        replay = rb.replay_add(replay, chunk, jax.random.uniform(k_prio, (k,)), jnp.ones(k, bool))
        index, _ = rb.sample_proportional(replay, k_sample, batch)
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
        # correctness: after priorities 5 and 2 are set, a new item gets the maximum, 5 (a
        # flat buffer's item i pairs adds i and i + 1: the fifth add completes item 3)
        state = buffer.init(item)
        for i in range(4):
            state = buffer.add(state, jax.tree.map(lambda x, i=i: x + i, item))
        state = buffer.set_priorities(state, jnp.array([0, 1]), jnp.array([5.0, 2.0]))
        state = buffer.add(state, item)
        leaves = np.asarray(state.sum_tree_state.nodes)[-capacity:]
        result["flashbax_new_item_gets_max_priority"] = bool(leaves[3] == 5.0)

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


def bench_scaling(args) -> dict:
    """The effect of the fixed input scaling (``DQNConfig.scale_inputs``): DQN with and
    without it, the same seeds, random restart and epsilon decay 0.995 (the learning
    tests' settings); every 100 episodes the greedy policy's exact GRP from the start cells
    (the thesis keeps the best snapshot) and the mean discounted return. Not a speed test."""
    from agents.dqn import DQN, DQNConfig
    from experiments.evaluate import start_grp_curves

    env = Racetrack(load_track(args.map))
    train_params = EnvParams(noise_prob=args.noise, random_start=True)
    blocks = args.episodes // 100
    result = {"map": args.map, "noise_prob": args.noise, "episodes": blocks * 100, "seeds": args.seeds}
    for scaled in (True, False):
        config = DQNConfig(eps_decay=0.995, capacity=min(1 << 20, args.episodes * 100), scale_inputs=scaled)
        learner = DQN(env, train_params, config, total_episodes=args.episodes)
        start = time.perf_counter()
        curves, _, records = start_grp_curves(
            env, train_params, learner, args.seeds, blocks * 100, jax.random.key(0)
        )
        name = "scaled" if scaled else "unscaled"
        best = curves.max(1)
        result[f"{name}_best_start_grp_per_seed"] = best.tolist()
        result[f"{name}_median_best_start_grp"] = float(np.median(best))
        result[f"{name}_final_start_grp_per_seed"] = curves[:, -1].tolist()
        result[f"{name}_mean_return_last_500_episodes"] = (
            records["discounted_return"][:, -500:].mean(1).tolist()
        )
        result[f"{name}_start_grp_curves"] = curves.tolist()
        result[f"{name}_seconds"] = time.perf_counter() - start
    return result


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


BENCHES = {
    "env": bench_env,
    "dsmc": bench_dsmc,
    "train": bench_train,
    "replay": bench_replay,
    "esr": bench_esr,
    "scaling": bench_scaling,
}
# per-measurement defaults of the shared options (a learning experiment wants a map that
# DQN solves in a few thousand episodes; the speed measurements use the larger maze)
DEFAULTS = {"map": "maze", "noise": 0.25, "episodes": 5000, "seeds": 1}
DEFAULTS_BY_NAME = {"scaling": {"map": "barto-small", "noise": 0.1, "episodes": 3000, "seeds": 4}}


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__)
    parser.add_argument("name", choices=sorted(BENCHES), help="which measurement to run")
    parser.add_argument("--out", type=Path, default=Path("bench-results"), help="folder for the JSON results")
    parser.add_argument("--map", help="racetrackgym map name (default maze; scaling: barto-small)")
    parser.add_argument("--noise", type=float, help="noise probability (default 0.25; scaling: 0.1)")
    parser.add_argument("--batch", type=int, default=65_536, help="env: episodes stepped at once")
    parser.add_argument("--horizon", type=int, default=100, help="env: steps per jitted block")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats (rounds); medians are reported")
    parser.add_argument(
        "--updates", type=int, default=200, help="train: gradient steps in the bare-cost scan"
    )
    parser.add_argument("--block-episodes", type=int, default=50, help="train: episodes per timed block")
    parser.add_argument(
        "--log-capacity", type=int, default=20, help="replay: buffer capacity 2^N per seed, N in [10, 26]"
    )
    parser.add_argument(
        "--episodes", type=int, help="esr, scaling: episodes per run, a multiple of 100 (5000; 3000)"
    )
    parser.add_argument("--w", type=int, default=1000, help="esr: W, pre-training episodes")
    parser.add_argument("--u", type=int, default=2000, help="esr: U, episodes between pseudo selections")
    parser.add_argument("--seeds", type=int, help="esr, scaling: seeds per run (1; 4)")
    parser.add_argument(
        "--seconds", type=float, default=5.0, help="time given to the reference implementation"
    )
    args = parser.parse_args(argv)
    for name, value in {**DEFAULTS, **DEFAULTS_BY_NAME.get(args.name, {})}.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.episodes % 100 and args.name in ("esr", "scaling"):
        parser.error("--episodes must be a multiple of 100")
    if not 10 <= args.log_capacity <= 26:
        parser.error("--log-capacity must lie in [10, 26] (the buffer must hold a 512 batch)")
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
