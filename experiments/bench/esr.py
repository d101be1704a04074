"""ESR's cost per gradient step: the same run with plain DQN and with EIDP (GRP, random
strategy, single cell) under the statistical and the exact engine, each timed whole (the
driver, the stages, the records) and divided by its gradient steps. Per gradient step,
not per episode budget: pseudo starts change how long episodes are."""

from __future__ import annotations

import time

import jax

from agents.dqn import DQNConfig
from dsmc.esr import Run, RunConfig, StageConfig
from experiments.bench.harness import interleaved, median_ratio


def add_arguments(parser) -> None:
    parser.add_argument("--episodes", type=int, default=5000, help="episodes per run, a multiple of 100")
    parser.add_argument("--w", type=int, default=1000, help="W, pre-training episodes")
    parser.add_argument("--u", type=int, default=2000, help="U, episodes between pseudo selections")
    parser.add_argument("--seeds", type=int, default=1, help="seeds per run")


def timed_run(args, stage: StageConfig):
    """A function that runs the whole configuration and returns its seconds per gradient
    step (all seeds together), compiled beforehand."""
    config = RunConfig(
        map=args.map, noise=args.noise, episodes=args.episodes, seeds=args.seeds, stage=stage,
        dqn=DQNConfig(capacity=min(1 << 20, args.episodes * 100)), snapshot_every=100,
    )  # fmt: skip
    run = Run(config)

    def once():
        start = time.perf_counter()
        out = [result for _, result in run.calls(run.init(jax.random.key(0)))]
        seconds = time.perf_counter() - start
        return seconds / (sum(r.useful_steps for r in out) / run.learner.update_every)

    once()  # compile every batch size the run meets
    return once


def run(args) -> dict:
    kw = {"W": args.w, "L": 100, "U": args.u}
    eidp = {"method": "eidp", "strategy": "random", "limit": "single"}
    times = interleaved(
        {
            "plain": timed_run(args, StageConfig(**kw)),
            "smc": timed_run(args, StageConfig(**eidp, **kw)),
            "exact": timed_run(args, StageConfig(**eidp, evaluation="exact", **kw)),
        },
        args.repeats,
    )
    return {
        "map": args.map,
        "noise_prob": args.noise,
        "episodes": args.episodes,
        "seeds": args.seeds,
        "W_L_U": [args.w, 100, args.u],
        "seconds_per_gradient_step": {name: sorted(t)[len(t) // 2] for name, t in times.items()},
        "overhead_per_gradient_step_smc": median_ratio(times, "smc", "plain"),
        "overhead_per_gradient_step_exact": median_ratio(times, "exact", "plain"),
        "times": times,
    }
