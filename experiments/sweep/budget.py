"""What a grid costs before it runs: the memory check that refuses a run that cannot fit,
and the measured time estimate of ``--dry-run``."""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import jax

import dsmc
from dsmc.esr import Run, seed_policy
from dsmc.smc import DEFAULT_CHUNK
from experiments.sweep.errors import SweepError
from experiments.sweep.folder import SweepFolder
from experiments.sweep.presets import Job
from racetrack_jax import Racetrack, load_track


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Seconds one run takes here: ``likely`` (with a range ``low``-``high``) and where its
    episode length came from (``basis``)."""

    low: float
    likely: float
    high: float
    basis: str


CALIBRATION = Path(__file__).resolve().parents[2] / "results" / "reproduction"  # runs kept in the repository


def finished_lengths(folders: list[Path]) -> dict[tuple, float]:
    """Mean episode length (environment steps per episode) of finished runs in ``folders``,
    per (map, noise, learner, method): what a run of the same kind will take."""
    lengths: dict[tuple, list[float]] = {}
    for folder in folders:
        sweep = SweepFolder(folder)
        for name in sweep.finished():
            try:
                row = sweep.run(name).summary()["row"]
                key = (row["map"], float(row["noise"]), row["learner"], row["method"])
                lengths.setdefault(key, []).append(float(row["mean_episode_length"]))
            except (SweepError, ValueError, KeyError):
                continue  # an older or unreadable summary: no calibration from it
    return {k: sum(v) / len(v) for k, v in lengths.items()}


@dataclasses.dataclass(frozen=True)
class Probe:
    """What a short compiled run of a job's kind measured, all seeds together: seconds per
    environment step (the step and its gradient step) and per episode beyond its steps (the
    reset, the records, the L-stage's share), the early episode length, and the final
    evaluation's unit cost (``evaluation_s``): seconds of one exact evaluation of a
    snapshot, or seconds per rollout step of a statistical one."""

    step_s: float
    episode_s: float
    early_length: float
    evaluation_s: float


def _timed(config) -> tuple[float, float, Run, object]:
    """Train ``config`` twice, the second time compiled: (seconds the second took, its
    steps per seed, the run, its final state)."""
    run = Run(config)
    for _ in range(2):
        state, started = run.init(jax.random.key(0)), time.perf_counter()
        results = [result for _, result in run.calls(state)]
        seconds = time.perf_counter() - started
    steps = sum(r.computed_steps for r in results) / config.seeds
    return seconds, steps, run, state


@functools.lru_cache(maxsize=64)  # one training probe per kind of run in a process
def _train_probe(probe_config) -> tuple[float, float, float, Run, object]:
    """Train ``probe_config`` (two blocks with their stages): (seconds per step, seconds per
    episode beyond its steps, early episode length, the run, its policy). Early episodes
    are far shorter than a finished run's (docs/measurements.md), so a per-episode cost
    weighs on them: the same probe with one-step episodes (``max_steps = 1``) measures it."""
    seconds, steps, probe, state = _timed(probe_config)
    episodes = probe_config.episodes
    per_one_step_episode = _timed(dataclasses.replace(probe_config, max_steps=1))[0] / episodes
    step_s, episode_s = seconds / steps, 0.0
    if steps > 1.5 * episodes:  # long enough to tell the two costs apart
        step_s = max((seconds - per_one_step_episode * episodes) / (steps - episodes), 0.1 * step_s)
        episode_s = max(per_one_step_episode - step_s, 0.0)
    policy = seed_policy(probe.learner, probe.all_seeds(state).learner, 0)
    return step_s, episode_s, steps / episodes, probe, policy


@functools.lru_cache(maxsize=64)
def _probe(probe_config, engine: str) -> Probe:
    """The training probe and ``engine``'s evaluation of its policy, each run twice (the
    second compiled); only that engine is built (an exact evaluation cannot be on a map too
    large for it)."""
    step_s, episode_s, early, probe, policy = _train_probe(probe_config)
    for _ in range(2):
        started = time.perf_counter()
        if engine == "exact":
            jax.block_until_ready(dsmc.exact(probe.env, probe.env_params, policy).grp)
            evaluation_s = time.perf_counter() - started
        else:  # enough episodes to fill the rollout pool a few times
            pos, vel = dsmc.start_states(probe.env)
            runs = -(-4 * DEFAULT_CHUNK // len(pos))
            result = dsmc.evaluate(
                probe.env, probe.env_params, policy, pos, vel, jax.random.key(0), runs=runs
            )
            steps = float(result.mean_length.sum()) * runs
            evaluation_s = (time.perf_counter() - started) / max(steps, 1.0)
    return Probe(step_s, episode_s, early, evaluation_s)


def final_cost(cfg, probe: Probe, engine: str, length: float, tied: int = 1) -> float:
    """Seconds of a run's final evaluation: every snapshot of every seed from the start
    states, then the global evaluation of the best, or with smc of each of ``tied`` tied
    snapshots (up to 10: a run whose estimates never leave 0 ties at every snapshot). A
    statistical episode is taken to be as long as a training episode."""
    snapshots = -(-cfg.episodes // cfg.snapshot_every)
    if engine == "exact":
        return (snapshots * cfg.seeds + 1) * probe.evaluation_s
    track = load_track(cfg.map)
    runs = dsmc.sample_size(0.05, 0.05, 1.0)  # the final evaluation's: dsmc.evaluate's defaults
    episodes = snapshots * cfg.seeds * len(track.start_cells) + min(tied, snapshots) * len(track.free_cells)
    return episodes * runs * length * probe.evaluation_s


def estimate(jobs: list[Job], folders: list[Path] = (), engine: str = "exact") -> list[Estimate]:
    """Seconds per job on this machine: episodes x (episode length x the probe's seconds per
    step + its seconds per episode), plus the final evaluation with ``engine`` (``final_cost``;
    with smc one global evaluation is likely, 10 the most).
    The episode length is the mean of finished runs of the same map, noise, learner and
    method in ``folders`` (and in the repository's results/reproduction), with a range of
    0.67-1.5 times it; with none, the likely figure is the geometric mean of the early
    length (low) and max_steps (high)."""
    lengths = finished_lengths([*folders, CALIBRATION])
    out = []
    for job in jobs:
        cfg = job.config
        block = cfg.stage.block  # two blocks with their stages
        stage = dataclasses.replace(cfg.stage, W=block, U=block)
        probe = _probe(
            dataclasses.replace(cfg, episodes=2 * block, stage=stage, snapshot_every=block), engine
        )
        cost = lambda length, tied=1, cfg=cfg, probe=probe: (
            cfg.episodes * (length * probe.step_s + probe.episode_s)
            + final_cost(cfg, probe, engine, length, tied)
        )
        known = lengths.get((cfg.map, float(cfg.noise), cfg.learner, cfg.stage.method))
        if known is not None:
            out.append(Estimate(cost(0.67 * known), cost(known), cost(1.5 * known, 10), "finished runs"))
        else:
            likely = (probe.early_length * cfg.max_steps) ** 0.5
            out.append(
                Estimate(cost(probe.early_length), cost(likely), cost(cfg.max_steps, 10), "uncalibrated")
            )
    return out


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


def print_estimate(jobs: list[Job], costs: list[Estimate], memory: list[float], space: list[float]) -> None:
    head = f"{'agent':<44} {'map':<16} {'seeds':>5} {'episodes':>9} {'replay GiB':>10} {'states GiB':>10}"
    print(f"{head} {'hours (likely, range)':>24}  basis")
    for job, cost, need, states in zip(jobs, costs, memory, space, strict=True):
        hours = f"{cost.likely / 3600:.2f} ({cost.low / 3600:.2f}-{cost.high / 3600:.2f})"
        print(
            f"{job.agent:<44} {job.map:<16} {job.config.seeds:>5} {job.config.episodes:>9} "
            f"{need / 2**30:>10.2f} {states / 2**30:>10.2f} {hours:>24}  {cost.basis}"
        )
    likely, low, high = (sum(getattr(c, f) for c in costs) / 3600 for f in ("likely", "low", "high"))
    print(
        f"{len(jobs)} runs, estimated {likely:.1f} hours in total on this machine ({low:.1f} to {high:.1f})"
    )
    print(
        "(each run one after another; --jobs N runs N at once. Basis: the episode length of finished runs "
        "of the same kind, or uncalibrated: between the early episode length and max_steps)"
    )
    largest = max(2 * m + x for m, x in zip(memory, space, strict=True))
    print(
        f"memory of the largest run: {largest / 2**30:.2f} GiB (machine: {physical_memory() / 2**30:.1f} GiB)"
    )
