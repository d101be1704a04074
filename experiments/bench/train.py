"""Seconds per DQN gradient step against the bare cost of the work, and the useful-work
fraction of a 5-seed run: (a) the bare step (``agents.dqn.td_loss`` on a 512 batch, its
gradient and the Adam step), (a5) the same with 5 seeds vmapped, per seed, (at) the bare
step with the target network's forward pass and soft update (Algorithm 2 lines 11-14 with
no data handling), (at5) that with 5 seeds vmapped, per seed, (b) the training loop, (c)
the loop with 5 seeds vmapped, per seed and per useful gradient step (idle seed slots
count against it), (b3) the loop with 3-step targets (``DQNConfig.n_step``), (d) PPO
environment steps per second. Interleaved rounds; medians.
The kernels per iteration of (at) and of the loop's chunk (4 steps and the update) are
counted in the compiled programs: a figure that does not drift with the machine's load.
(b)/(at) and (c)/(at5) are the loop's cost over the same arithmetic; (a) and (a5) leave
out the target network, which the loop must run, so (c)/(a5) is at least (at5)/(a5)."""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from agents import replay as rb
from agents.dqn import DQN, DQNConfig, td_loss
from agents.loop import Spec, advance, init_state
from agents.ppo import PPO, PPOConfig
from agents.starts import default_starts
from experiments.bench.harness import interleaved, kernels_per_iteration, median_ratio
from racetrack_jax import EnvParams, Racetrack, load_track


def add_arguments(parser) -> None:
    parser.add_argument("--updates", type=int, default=200, help="gradient steps in the bare-cost scan")
    parser.add_argument("--block-episodes", type=int, default=50, help="episodes per seed per timed call")
    parser.add_argument(
        "--run-episodes", type=int, default=1000, help="episodes of the 5-seed run (useful fraction)"
    )


def bare_cost(learner: DQN, updates: int, seeds: int | None, with_target: bool = False):
    """(a function timing the seconds per bare gradient step, per seed when vmapped over
    ``seeds``; the kernels of one step). Each seed has
    its own minibatch, as in the loop: a batch shared by the seeds would let XLA merge
    their first layers into one wide matrix product, which the loop never can."""
    config = learner.config
    batch = config.batch_size
    shape = (batch,) if seeds is None else (seeds, batch)
    data = {
        "obs": jax.random.normal(jax.random.key(1), (*shape, 15)),
        "next_obs": jax.random.normal(jax.random.key(5), (*shape, 15)),
        "action": jax.random.randint(jax.random.key(2), shape, 0, 9),
        "reward": jax.random.normal(jax.random.key(3), shape),
    }
    # without the target network: every target is terminal (y = r), the forward pass is cut
    terminal = jnp.full(batch, not with_target)
    weight = jnp.ones(batch)

    def step(params, target_params, opt_state, d):
        loss = lambda p: td_loss(
            learner.q_values, p, target_params, d["obs"], d["action"], d["reward"], d["next_obs"], terminal,
            weight, config.gamma,
        )[0]  # fmt: skip
        updates_, opt_state = learner.optimizer.update(jax.grad(loss)(params), opt_state, params)
        params = optax.apply_updates(params, updates_)
        if with_target:
            target_params = optax.incremental_update(params, target_params, config.tau)
        return params, target_params, opt_state

    step = step if seeds is None else jax.vmap(step)
    run = jax.jit(lambda po: jax.lax.scan(lambda c, _: (step(*c, data), None), po, None, length=updates)[0])
    states = [learner.init(jax.random.key(i)) for i in range(seeds or 1)]
    po = [(st.params, st.target_params, st.opt_state) for st in states]
    po = po[0] if seeds is None else jax.tree.map(lambda *x: jnp.stack(x), *po)
    run = run.lower(po).compile()  # compiled once: timed, and its kernels counted
    kernels = kernels_per_iteration(run)
    jax.block_until_ready(run(po))

    def once():
        start = time.perf_counter()
        jax.block_until_ready(run(po))
        return (time.perf_counter() - start) / updates / (seeds or 1)

    return once, kernels


def loop_cost(env, params, learner, seeds: int, block_episodes: int, per: str = "update", work=None):
    """(a function timing the seconds per useful gradient step per seed, or per
    environment step, of the loop; the kernels of one chunk), warmed up so that the buffer
    holds batches; the state is donated, as in real runs. Each call steps until a seed has
    finished ``block_episodes`` more episodes."""
    spec = Spec(env=env, params=params, learner=learner, observer=None, block=None, episodes=1)
    holder = {"state": init_state(spec, jax.random.key(4), range(seeds), default_starts(env, params))}
    call = jax.jit(lambda s, t: advance(spec, None, s, t), donate_argnums=0)
    call = call.lower(holder["state"], holder["state"].episodes).compile()  # timed, and counted
    kernels = kernels_per_iteration(call)

    def go():
        state = holder["state"]
        before = int(np.asarray(state.steps).sum())
        state, chunks = jax.block_until_ready(call(state, state.episodes + block_episodes))
        holder["state"] = state
        return int(np.asarray(state.steps).sum()) - before, int(chunks) * learner.update_every * seeds

    go()

    def once():
        start = time.perf_counter()
        useful, computed = go()
        seconds = time.perf_counter() - start
        if work is not None:
            work.append((useful, computed))
        return seconds / useful if per == "step" else seconds / (useful / learner.update_every)

    return once, kernels


def useful_fraction_config(map_name: str, noise: float, episodes: int, seeds: int, method: str):
    """The whole run whose useful fraction is measured (snapshots every 100); a ValueError
    where the arguments make no such run."""
    from dsmc.esr import RunConfig, StageConfig

    stage = {"method": method} | ({"strategy": "random", "limit": "single"} if method == "eidp" else {})
    return RunConfig(
        map=map_name, noise=noise, episodes=episodes, seeds=seeds, snapshot_every=100,
        stage=StageConfig(W=min(200, episodes), L=100, U=200, evaluation="exact", **stage),
        dqn=DQNConfig(eps_decay=0.995),
    )  # fmt: skip


def run_useful_fraction(config) -> float:
    """Useful / computed seed-steps of a whole run (``dsmc.esr.Run``)."""
    from dsmc.esr import Run

    run = Run(config)
    out = [result for _, result in run.calls(run.init(jax.random.key(0)))]
    return sum(r.useful_steps for r in out) / sum(r.computed_steps for r in out)


def run(args) -> dict:
    whole_runs = {  # first: arguments that make no such run are refused before any timing
        f"useful_fraction_{method}_{s}_seeds_{args.run_episodes}_episodes": useful_fraction_config(
            args.map, args.noise, args.run_episodes, s, method
        )
        for method in ("none", "eidp")
        for s in (3, 5)
    }
    env = Racetrack(load_track(args.map))
    params = EnvParams(noise_prob=args.noise)
    config = DQNConfig(capacity=1 << 20)
    learner = DQN(env, params, config, episodes=100_000)
    three_step = DQN(env, params, dataclasses.replace(config, n_step=3), episodes=100_000)
    n_seeds = 5
    ppo = PPO(env, params, PPOConfig(), episodes=100_000)
    work = []
    measured = {
        "a": bare_cost(learner, args.updates, None),
        "a5": bare_cost(learner, args.updates, n_seeds),
        "at": bare_cost(learner, args.updates, None, with_target=True),
        "at5": bare_cost(learner, args.updates, n_seeds, with_target=True),
        "b": loop_cost(env, params, learner, 1, args.block_episodes),
        "c": loop_cost(env, params, learner, n_seeds, args.block_episodes, work=work),
        "b3": loop_cost(env, params, three_step, 1, args.block_episodes),
        "ppo_step": loop_cost(env, params, ppo, 1, args.block_episodes, per="step"),
    }
    kernels = {name: k for name, (_, k) in measured.items()}
    times = interleaved({name: once for name, (once, _) in measured.items()}, args.repeats)
    med = {name: statistics.median(t) for name, t in times.items()}
    fractions = {name: run_useful_fraction(config) for name, config in whole_runs.items()}
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "replay_bytes_per_transition": rb.bytes_per_transition(learner.state_dtype, prioritized=False),
        "a_bare_gradient_step_seconds": med["a"],
        "a5_bare_gradient_step_per_seed_5_seeds": med["a5"],
        "at_gradient_step_with_target_network_seconds": med["at"],
        "at5_gradient_step_with_target_network_per_seed_5_seeds": med["at5"],
        "b_loop_seconds_per_gradient_step": med["b"],
        "c_loop_seconds_per_gradient_step_per_seed_5_seeds": med["c"],
        "b3_loop_seconds_per_gradient_step_3_step_targets": med["b3"],
        "ratio_b3_to_b": median_ratio(times, "b3", "b"),
        "ratio_b_to_a": median_ratio(times, "b", "a"),
        "ratio_c_to_b": median_ratio(times, "c", "b"),
        "ratio_a5_to_a": median_ratio(times, "a5", "a"),
        "ratio_c_to_a5": median_ratio(times, "c", "a5"),
        "ratio_at_to_a": median_ratio(times, "at", "a"),
        "ratio_b_to_at": median_ratio(times, "b", "at"),
        "ratio_c_to_at5": median_ratio(times, "c", "at5"),
        "ratio_at5_to_a5": median_ratio(times, "at5", "a5"),
        "d_ppo_env_steps_per_second": 1 / med["ppo_step"],
        "kernels_at_per_step": kernels["at"],
        "kernels_b_per_chunk": kernels["b"],
        "kernels_c_per_chunk_5_seeds": kernels["c"],
        # the 5-seed run's useful fraction: the timed calls of (c), and whole runs (where a
        # seed done with the run waits in the batch, computed but not useful, until the last)
        "useful_fraction_5_seeds": fractions[f"useful_fraction_none_5_seeds_{args.run_episodes}_episodes"],
        "useful_fraction_5_seeds_timed_calls": sum(u for u, _ in work) / max(sum(c for _, c in work), 1),
        **fractions,
        "times": times,
    }
