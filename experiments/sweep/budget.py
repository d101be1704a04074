"""What a grid costs before it runs: the memory check that refuses a run that cannot fit,
and the measured time estimate of ``--dry-run``."""

from __future__ import annotations

import dataclasses
import os
import time

import jax

import dsmc
from dsmc.esr import Run
from experiments.sweep.errors import SweepError
from experiments.sweep.presets import Job
from racetrack_jax import Racetrack, load_track


def estimate(jobs: list[Job]) -> list[tuple[float, float]]:
    """(low, high) seconds per job, timed on this machine: a compiled probe of two blocks
    (with their stages) of each distinct (learner, method, engine, map, seeds) gives the
    seconds per environment step of all seeds; low assumes the whole run keeps the
    measured (early, short) episode length, high assumes every episode runs to max_steps."""
    measured = {}
    costs = []
    for job in jobs:
        cfg = job.config
        key = (cfg.learner, cfg.stage.method, cfg.stage.evaluation, cfg.map, cfg.seeds)
        if key not in measured:
            block = cfg.stage.block
            stage = dataclasses.replace(cfg.stage, W=block, U=block)
            probe = Run(dataclasses.replace(cfg, episodes=2 * block, stage=stage, snapshot_every=block))
            for _ in range(2):  # the second pass runs compiled code
                state, started = probe.init(jax.random.key(0)), time.perf_counter()
                results_ = [result for _, result in probe.calls(state)]
                seconds = time.perf_counter() - started
            useful = sum(r.useful_steps for r in results_)
            computed = sum(r.computed_steps for r in results_)
            length = useful / (cfg.seeds * 2 * block)  # steps per episode
            measured[key] = (seconds / (computed / cfg.seeds), length)
        step_s, length = measured[key]
        costs.append((cfg.episodes * length * step_s, cfg.episodes * cfg.max_steps * step_s))
    return costs


def physical_memory() -> int:
    """Bytes of memory of this machine."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def space_memory(job: Job, final_eval: str) -> float:
    """Bytes of the exact state space a run builds: ESR's stages and pseudo tables live on
    it, and so does the exact final evaluation; 0 where the run needs none."""
    if not job.config.stage.staged and final_eval != "exact":
        return 0.0
    return float(dsmc.state_space_bytes(Racetrack(load_track(job.config.map))))


def check_memory(jobs: list[Job], replay: list[float], space: list[float]) -> None:
    """Refuse, before the first episode, a grid with a run that cannot fit this machine's
    memory: its replay buffers and per-episode records (``replay``), at a checkpoint a host
    copy of them (twice that), and the exact state space must fit in 80% of it. Runs run one at a time (per
    process), so the largest run counts."""
    limit = 0.8 * physical_memory()
    for job, need, states in zip(jobs, replay, space, strict=True):
        if 2 * need + states > limit:
            fix = "set a smaller [dqn] capacity (a FIFO ring), fewer episodes or fewer seeds"
            if states > limit / 2:
                fix = "this map's exact state space is too large for ESR or --final-eval exact; use --final-eval smc with a plain method"
            raise SweepError(
                f"run {job.slug} needs {need / 2**30:.1f} GiB of replay memory and records ({job.config.seeds} seeds; twice "
                f"that at a checkpoint) and {states / 2**30:.1f} GiB for the exact state space, more than this "
                f"machine's {limit / 2**30:.1f} GiB allow: {fix}"
            )


def print_estimate(
    jobs: list[Job], costs: list[tuple[float, float]], memory: list[float], space: list[float]
) -> None:
    head = f"{'agent':<44} {'map':<16} {'seeds':>5} {'episodes':>9} {'replay GiB':>10} {'states GiB':>10}"
    print(f"{head} {'hours (low-high)':>17}")
    for job, (low, high), need, states in zip(jobs, costs, memory, space, strict=True):
        hours = f"{low / 3600:.2f}-{high / 3600:.2f}"
        print(
            f"{job.agent:<44} {job.map:<16} {job.config.seeds:>5} {job.config.episodes:>9} "
            f"{need / 2**30:>10.2f} {states / 2**30:>10.2f} {hours:>17}"
        )
    low, high = (sum(c[i] for c in costs) / 3600 for i in (0, 1))
    print(f"{len(jobs)} runs, estimated {low:.1f} to {high:.1f} hours in total on this machine")
    print("(low: episodes as short as when training starts; high: every episode lasts max_steps)")
    largest = max(2 * m + x for m, x in zip(memory, space, strict=True))
    print(
        f"memory of the largest run: {largest / 2**30:.2f} GiB (machine: {physical_memory() / 2**30:.1f} GiB)"
    )
