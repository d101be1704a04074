"""What a grid costs before it runs: the memory check that refuses a run that cannot fit,
and the measured time estimate of ``--dry-run``."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import multiprocessing
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

import dsmc
from agents.dqn import replay_capacity
from dsmc.esr import Run, seed_policy
from dsmc.smc import DEFAULT_CHUNK
from experiments.sweep.calibration import Calibration, Estimate, committed_folders
from experiments.sweep.cores import usable_cores
from experiments.sweep.errors import SweepError
from experiments.sweep.executors import _die_with_parent
from experiments.sweep.folder import RunFolder, SweepFolder
from experiments.sweep.presets import Job, job_record
from racetrack_jax import Racetrack, load_track


def finished_lengths(folders: list[Path]) -> dict[tuple, float]:
    """Mean episode length (environment steps per episode) of finished runs in ``folders``,
    per (map, noise, learner, method): what a run of the same kind will take; and per
    (map, noise), over every kind: the next best guess for a kind not run yet."""
    lengths: dict[tuple, list[float]] = {}
    for folder in folders:
        sweep = SweepFolder(folder)
        for name in sweep.finished():
            try:
                row = sweep.run(name).summary()["row"]
                task, length = (row["map"], float(row["noise"])), float(row["mean_episode_length"])
                for key in (task, (*task, row["learner"], row["method"])):
                    lengths.setdefault(key, []).append(length)
            except (SweepError, ValueError, KeyError):
                continue  # an older or unreadable summary: no calibration from it
    return {k: sum(v) / len(v) for k, v in lengths.items()}


@dataclasses.dataclass(frozen=True)
class Probe:
    """What a short compiled run of a job's kind measured, all seeds together: seconds per
    environment step (the step and its gradient step) and per episode beyond its steps (the
    reset, the records), seconds of one seed's L-stage and U-stage (``l_stage_s``,
    ``u_stage_s``; 0 where the run has none), the probe's last episode length, and the final
    evaluation's unit cost (``evaluation_s``): seconds of one exact evaluation of a
    snapshot, or seconds per rollout step of a statistical one."""

    step_s: float
    episode_s: float
    l_stage_s: float
    u_stage_s: float
    probe_length: float
    evaluation_s: float


def _stage_seconds(run: Run, state) -> tuple[float, float]:
    """Seconds of one seed's L-stage and U-stage on seed 0 of ``state`` (each jitted, the
    fastest of three compiled calls); 0 where the run has none."""
    if run.hooks is None:
        return 0.0, 0.0
    row = jax.tree.map(lambda x: x[0], run.all_seeds(state))
    episode = jax.numpy.int32(run.config.stage.W)

    def seconds(stage) -> float:
        call = jax.jit(lambda learner, esr, starts, key: stage(learner, esr, starts, key, episode))
        times = []
        for i in range(4):  # the first compiles
            started = time.perf_counter()
            jax.block_until_ready(call(row.learner, row.hook_state, row.starts, jax.random.key(i)))
            times.append(time.perf_counter() - started)
        return min(times[1:])

    return seconds(run.hooks.l_stage), seconds(run.hooks.u_stage) if run.restarts else 0.0


PROBE_EPISODES = 3000  # enough for epsilon to decay and episodes to grow several-fold


def probe_config(cfg):
    """The training probe of ``cfg``'s kind: the same run cut to blocks of L episodes (5 to
    PROBE_EPISODES / L of them, no more than the run has), a snapshot each block, its one
    U-stage at W = L, and the run's replay capacity (sampling from a buffer of 10^7
    transitions costs more per step than from the probe's own 3 x 10^5)."""
    block = cfg.stage.block
    blocks = max(5, min(PROBE_EPISODES // block, cfg.episodes // block))
    stage = dataclasses.replace(cfg.stage, W=block, U=(blocks - 1) * block)
    dqn = dataclasses.replace(cfg.dqn, capacity=replay_capacity(cfg.dqn, cfg.episodes, cfg.max_steps))
    return dataclasses.replace(cfg, episodes=blocks * block, stage=stage, snapshot_every=block, dqn=dqn)


@functools.lru_cache(maxsize=64)  # one training probe per kind of run in a process
def _train_probe(config) -> tuple[float, float, float, float, float, Run, object]:
    """Train ``config`` (``probe_config``) once, timing each block: (seconds per step,
    seconds per episode beyond its steps, of one seed's L-stage, of its U-stage, the last
    blocks' episode length, the run, its policy). The stages are timed on their own and
    taken out of each block's time; the blocks' episodes grow from about 3.5 steps to tens
    as epsilon decays, and a line fitted to their (steps, seconds) separates the cost per
    step from the cost per episode (a run's episodes are longer than any probe's:
    docs/measurements.md). The first two blocks (compilation, the U-stage) are left out, and
    so is a block that took more than twice the median seconds per step (a stall of the
    machine; before session 13, also the recompilation when a seed finished first)."""
    run, seeds, block = Run(config), config.seeds, config.stage.block
    state = run.init(jax.random.key(0))
    steps, seconds, started = [], [], time.perf_counter()
    for _, result in run.calls(state):
        steps.append(result.computed_steps / seeds)
        seconds.append(time.perf_counter() - started)
        started = time.perf_counter()
    l_stage_s, u_stage_s = _stage_seconds(run, state)
    x = np.asarray(steps[2:])
    y = np.asarray(seconds[2:]) - seeds * l_stage_s  # 0 without stages
    kept = y / x <= 2 * np.median(y / x)
    x, y = x[kept], y[kept]
    step_s, block_s = np.polyfit(x, y, 1) if np.ptp(x) > 0.2 * x.mean() else (y.sum() / x.sum(), 0.0)
    if step_s <= 0:  # no growth to fit a slope to: all of it per step
        step_s, block_s = y.sum() / x.sum(), 0.0
    policy = seed_policy(run.learner, run.all_seeds(state).learner, 0)
    length = float(x[-2:].mean()) / block
    return float(step_s), max(float(block_s), 0.0) / block, l_stage_s, u_stage_s, length, run, policy


@functools.lru_cache(maxsize=64)
def _probe(config, engine: str) -> Probe:
    """The training probe and ``engine``'s evaluation of its policy, each run twice (the
    second compiled); only that engine is built (an exact evaluation cannot be on a map too
    large for it)."""
    step_s, episode_s, l_stage_s, u_stage_s, length, probe, policy = _train_probe(config)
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
    return Probe(step_s, episode_s, l_stage_s, u_stage_s, length, evaluation_s)


def _shared_step_seconds(config) -> float:
    """Seconds per step of ``config``'s training probe in a fresh process (a pool worker)."""
    return _train_probe(config)[0]


def sharing_factor(job: Job, n_jobs: int) -> float:
    """How many times as long a run takes beside ``n_jobs - 1`` others as alone: the
    training probe of ``job``'s kind, started in ``n_jobs`` processes at once (as the local
    executor runs them), against its seconds per step alone. A run's XLA computations use
    more than one core when they can, so runs at once slow each other even with one core
    each (docs/measurements.md); at least 1, as a smaller ratio is timing noise."""
    print(f"probing {n_jobs} runs at once ({job.agent} @ {job.map})", file=sys.stderr, flush=True)
    config = probe_config(job.config)
    alone = _train_probe(config)[0]
    context = multiprocessing.get_context("spawn")  # JAX holds threads: no fork
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=n_jobs, mp_context=context, initializer=_die_with_parent, initargs=(os.getpid(),)
    ) as pool:  # like the executor's pool: its workers end with a killed dry run
        shared = list(pool.map(_shared_step_seconds, [config] * n_jobs))
    return max(1.0, float(np.mean(shared)) / alone)


def wall_seconds(seconds: list[float], n_jobs: int) -> float:
    """Wall seconds of runs taking ``seconds`` each when ``n_jobs`` run at once, each started
    in grid order on the first worker free (the local executor's pool)."""
    free_at = [0.0] * max(1, n_jobs)
    for cost in seconds:
        k = free_at.index(min(free_at))
        free_at[k] += cost
    return max(free_at)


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


def remaining_share(job: Job, out: Path | None) -> float:
    """The share of ``job``'s work still to do in the results folder ``out``: 0 for a finished
    run of the same configuration, the episodes after its last call file for a partial one,
    1 for none (or one of another configuration, which the sweep refuses)."""
    if out is None:
        return 1.0
    folder = RunFolder(out, job.slug)
    try:
        if not folder.started or folder.compatible(job_record(job)):
            return 1.0
        if folder.summary() is not None:
            return 0.0
    except SweepError:
        return 1.0  # an unreadable file: the sweep says what to do with it
    ends = job.config.schedule.call_ends(job.config.snapshot_every)
    done = min(folder.n_calls, len(ends))
    return 1.0 - (ends[done - 1] / job.config.episodes if done else 0.0)


def _probed(job: Job, probe: Probe, engine: str, lengths: dict, sibling: str) -> Estimate:
    """``job``'s seconds from a training probe of its kind (``sibling``'s, the first job of
    that kind): episodes x (episode length x seconds per step + seconds per episode), each
    seed's L- and U-stages (``RunConfig.schedule``) at the probe's cost of one, and the final
    evaluation (``final_cost``; with smc one global evaluation is likely, 10 the most). The
    episode length is the mean of finished runs of the same map, noise, learner and method
    (``lengths``), with a range of 0.67-1.5 times it; with none of that kind, of any kind on
    the same map and noise; with none, the geometric mean of the probe's length (low) and
    max_steps (high)."""
    cfg = job.config
    n_l, n_u = cfg.schedule.counts()
    cost = lambda length, tied=1: (
        cfg.episodes * (length * probe.step_s + probe.episode_s)
        + cfg.seeds * (n_l * probe.l_stage_s + n_u * probe.u_stage_s)
        + final_cost(cfg, probe, engine, length, tied)
    )
    of = "" if sibling == job.agent else f" of {sibling}"
    task = (cfg.map, float(cfg.noise))
    kind, known = "lengths of its kind", lengths.get((*task, cfg.learner, cfg.stage.method))
    if known is None:
        kind, known = "lengths of the map", lengths.get(task)
    if known is not None:
        return Estimate(cost(0.67 * known), cost(known), cost(1.5 * known, 10), f"probe{of}, {kind}")
    likely = (probe.probe_length * cfg.max_steps) ** 0.5
    return Estimate(
        cost(probe.probe_length), cost(likely), cost(cfg.max_steps, 10), f"probe{of}, uncalibrated"
    )


def estimate(
    jobs: list[Job], out: Path | None = None, engine: str = "exact", calibration: Calibration | None = None
) -> list[Estimate]:
    """Seconds per job on this machine, for the work not yet done in ``out``: a finished run
    costs 0; a run that ``calibration`` (the committed runs) covers costs what they took,
    scaled to this machine; any other is probed, one training probe per kind of run (map,
    noise, learner, method, network widths, seeds), its episode length from finished runs (``_probed``)."""
    lengths = finished_lengths([*([out] if out else []), *committed_folders()])
    probes: dict[tuple, tuple[str, Probe]] = {}
    result = []
    for k, job in enumerate(jobs):
        cfg, share = job.config, remaining_share(job, out)
        if share == 0:
            found = Estimate(0.0, 0.0, 0.0, "finished")
        else:
            found = calibration.estimate(job, engine) if calibration else None
        if found is None:
            kind = (
                cfg.map,
                float(cfg.noise),
                cfg.learner,
                cfg.stage.method,
                cfg.learner_config.hidden,
                cfg.seeds,
            )
            if kind not in probes:
                print(
                    f"probing {job.agent} @ {job.map} ({k + 1} of {len(jobs)})", file=sys.stderr, flush=True
                )
                probes[kind] = (job.agent, _probe(probe_config(cfg), engine))
            sibling, probe = probes[kind]
            found = _probed(job, probe, engine, lengths, sibling)
        result.append(
            Estimate(share * found.low, share * found.likely, share * found.high, found.basis)
            if share < 1
            else found
        )
    return result


def physical_memory() -> int:
    """Bytes of memory of this machine."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def space_memory(job: Job, final_eval: str) -> float:
    """Bytes of the exact state space a run builds: ESR's stages and pseudo tables live on
    it, and so does the exact final evaluation; 0 where the run needs none."""
    if not job.config.stage.staged and final_eval != "exact":
        return 0.0
    return float(dsmc.state_space_bytes(Racetrack(load_track(job.config.map))))


def check_memory(jobs: list[Job], learners: list[float], space: list[float]) -> None:
    """Refuse, before the first episode, a grid with a run that cannot fit this machine's
    memory: its learners' state (networks, optimiser moments, replay buffers) and per-episode
    records (``learners``), at a checkpoint a host copy of them (twice that), and the exact
    state space must fit in 80% of it. Runs run one at a time (per process), so the largest
    run counts."""
    limit = 0.8 * physical_memory()
    for job, need, states in zip(jobs, learners, space, strict=True):
        if 2 * need + states > limit:
            fix = "set a smaller [dqn] capacity (a FIFO ring), fewer episodes or fewer seeds"
            if states > limit / 2:
                fix = "this map's exact state space is too large for ESR or --final-eval exact; use --final-eval smc with a plain method"
            raise SweepError(
                f"run {job.slug} needs {need / 2**30:.1f} GiB for its learners (networks, optimiser, replay) and records ({job.config.seeds} seeds; twice "
                f"that at a checkpoint) and {states / 2**30:.1f} GiB for the exact state space, more than this "
                f"machine's {limit / 2**30:.1f} GiB allow: {fix}"
            )


def print_estimate(
    jobs: list[Job],
    costs: list[Estimate],
    memory: list[float],
    space: list[float],
    n_jobs: int = 1,
    factor: float = 1.0,
    load: float = 0.0,
) -> None:
    """The grid's table and totals, and with ``n_jobs`` at once the grid's wall time: a
    probed run ``factor`` (``sharing_factor``) times as long as alone, a calibrated one as
    long as its committed run took (they ran two at once on 2 cores). ``load``: the load
    average before the estimate measured anything; from 0.5 the table says that its
    speed and probes were measured beside other work (the hours are then those of runs
    beside it, not of the machine free: docs/measurements.md)."""
    head = f"{'agent':<44} {'map':<16} {'seeds':>5} {'episodes':>9} {'learner GiB':>11} {'states GiB':>10}"
    print(f"{head} {'hours (likely, range)':>24}  basis")
    for job, cost, need, states in zip(jobs, costs, memory, space, strict=True):
        hours = f"{cost.likely / 3600:.2f} ({cost.low / 3600:.2f}-{cost.high / 3600:.2f})"
        print(
            f"{job.agent:<44} {job.map:<16} {job.config.seeds:>5} {job.config.episodes:>9} "
            f"{need / 2**30:>11.2f} {states / 2**30:>10.2f} {hours:>24}  {cost.basis}"
        )
    likely, low, high = (sum(getattr(c, f) for c in costs) / 3600 for f in ("likely", "low", "high"))
    print(
        f"{len(jobs)} runs, estimated {likely:.1f} hours in total on this machine ({low:.1f} to {high:.1f})"
    )
    if n_jobs > 1:
        shared = lambda c, f: getattr(c, f) * (factor if c.basis.startswith("probe") else 1.0)
        wall = [wall_seconds([shared(c, f) for c in costs], n_jobs) / 3600 for f in ("likely", "low", "high")]
        shared_note = (
            f"; a probed run takes {factor:.2f} times as long beside {n_jobs - 1} other{'s' if n_jobs > 2 else ''} "
            f"(measured: {n_jobs} probes at once)"
            if any(c.basis.startswith("probe") for c in costs)
            else ""
        )
        print(
            f"with --jobs {n_jobs}: {wall[0]:.1f} hours of wall time ({wall[1]:.1f} to {wall[2]:.1f}){shared_note}"
        )
    print(
        "(basis: 'committed run' is the time a run of the same configuration kept in results/ took, two "
        "runs at once on a 2-core machine, scaled by episodes x seeds and by this machine's speed against "
        "that one's; 'committed runs of kind' the same from runs of the map, noise, learner, method and "
        "network widths; 'probe' a short training run here, alone, with the episode length of finished runs "
        "of its kind, of the map, or uncalibrated: between the probe's and max_steps. Anything else the "
        "machine runs meanwhile slows the runs further)"
    )
    if load >= 0.5:
        print(
            f"the machine was busy while this was measured (load average {load:.1f} on {usable_cores()} cores): "
            "the speed against the committed runs' machine and any probe include that work, so these "
            "hours are for runs beside it; run --dry-run with the cores free for the machine's own"
        )
    largest = max(2 * m + x for m, x in zip(memory, space, strict=True))
    print(
        f"memory of the largest run: {largest / 2**30:.2f} GiB (machine: {physical_memory() / 2**30:.1f} GiB)"
    )
