"""One run of a grid, resumable: train it call by call into its run folder (a checkpoint
after each call), then evaluate its snapshots and write its summary."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

import dsmc
from dsmc.esr import CallResult, DivergenceError, Run, watch_divergence
from experiments.evaluate import final_evaluation
from experiments.sweep.budget import physical_memory
from experiments.sweep.cores import cpu_model, cpu_vector_isa
from experiments.sweep.errors import SweepError
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import Job, job_record
from experiments.sweep.progress import CallStats, Progress


def check_folder(folder: RunFolder, job: Job) -> None:
    """The folder holds this job's run or none, whether finished or not: a diverged run of
    another configuration starts afresh; any other changed configuration is refused, naming
    what changed, and so are a run's files without the ``config.json`` that says whose they
    are (nothing is adopted that cannot be shown to match)."""
    wanted, stored = job_record(job), folder.stored_config()
    if stored is None:
        if folder.holds_state():
            raise SweepError(
                f"{folder.path} holds a run's files but no config.json, so nothing shows which "
                f"configuration they are of; run again with --restart-run {folder.slug} to discard them"
            )
    else:
        changes = folder.compatible(wanted)
        track = (stored.get("track_sha1"), wanted["track_sha1"])
        if (
            changes or track[0] != track[1]
        ) and folder.diverged:  # the diverged run is of no use: start afresh
            folder.discard()
        elif changes:
            kind = "finished run" if folder.summary() is not None else "run"
            raise SweepError(
                f"{folder.path} holds a {kind} of a different configuration ({'; '.join(changes)}); "
                f"run again with --restart-run {folder.slug} to discard it, or use another --out"
            )
        elif track[0] != track[1]:
            raise SweepError(
                f"the track {job.config.map!r} changed since the run in {folder.path} started (content "
                f"{track[0]} -> {track[1]}); restore it, or use another --out"
            )


def call_stats(result: CallResult) -> CallStats:
    """What one call reports on the progress line: useful fraction, E(J_O) and psi, the
    pseudo frontier of its last U-stage, loss and max |Q|."""
    records, e_orig, psi, frontier = result.records, None, None, None
    if "e_orig" in records and np.isfinite(records["psi"][-1]).all():
        e_orig, psi = float(records["e_orig"][-1].mean()), float(records["psi"][-1].mean())
    pseudo = result.selections.get("frontier_pseudo")  # [selections, S, 3]
    if pseudo is not None and len(pseudo) and np.isfinite(pseudo[-1]).any():
        frontier = tuple(float(x) for x in np.nanmin(pseudo[-1], 0))  # each the least over seeds
    return CallStats(
        result.useful_fraction, e_orig, psi, frontier, float(records["loss"].mean()),
        float(records["q_abs_max"].max()),
    )  # fmt: skip


def run_job(job: Job, out: Path, final_eval: str = "exact", label: str = "", display=None) -> dict:
    """Train, evaluate and summarise one job into ``out`` / its slug, its progress on
    ``display`` (``experiments.sweep.progress``; plain lines by default); a finished run's
    summary is returned as it is."""
    folder = RunFolder(out, job.slug)
    check_folder(folder, job)
    if (summary := folder.summary()) is not None:
        if summary["row"].get("final_eval", final_eval) != final_eval:
            print(
                f"note: {job.slug} was finished with --final-eval {summary['row']['final_eval']}, and its row "
                f"keeps that; --restart-run {job.slug} trains and evaluates it afresh",
                file=sys.stderr,
            )
        return summary
    try:  # settings that need the track (B against its states, say) fail before any file is written
        run = Run(job.config)
    except ValueError as err:
        raise SweepError(f"run {job.slug}: {err}") from None
    folder.path.mkdir(parents=True, exist_ok=True)
    folder.write_config(job_record(job))
    plan = run.plan()
    state = run.init(jax.random.key(0))
    marked: dict[int, int] = {}
    loaded = folder.load_checkpoint(run.all_seeds(state))
    if loaded is not None:
        ckpt, marked = loaded
        state = run.resume(ckpt)
        folder.check_calls(state.emitted)
    done = state.emitted
    progress = Progress(folder.log, label or job.slug, job.config.episodes, display)
    first = plan[done - 1].end if done else 0
    started = time.perf_counter()
    progress.log_line(f"training from episode {first}" if done else "training", done=first)
    for i, result in run.calls(state):
        try:
            for news in watch_divergence(
                result.records, i, plan[i], job.config.on_divergence, marked, job.config.first_seed
            ):
                progress.log_line(f"marked: {news}")
        except DivergenceError as err:
            call = plan[i]
            folder.mark_diverged(
                {"seed": err.seed, "call": i, "episodes": [call.start, call.end], "what": err.what}
            )
            progress.log_line(f"stopped: {err}")
            raise SweepError(
                f"run {job.slug}: {err}; calls 0-{i - 1} are kept in {folder.path}. Change the "
                'configuration (a lower [dqn] lr, say) and run again, or set on_divergence = "mark"'
            ) from None
        folder.write_call(i, result)
        folder.save_checkpoint(run.checkpoint(state), marked)
        progress.update(plan[i].end, first, call_stats(result))
    n_snapshots = sum(call.snapshot for call in plan)
    progress.log_line(
        f"final evaluation ({final_eval}) of {n_snapshots} snapshots x {job.config.seeds} seeds"
    )
    # the optimal values need the exact state space: skipped (NaN) where it cannot fit
    with_optimal = final_eval == "exact" or dsmc.state_space_bytes(run.env) < 0.4 * physical_memory()
    summary = final_evaluation(
        run, job.agent, job.map, folder, run.all_seeds(state), engine=final_eval,
        diverged_seeds=sorted(marked), with_optimal=with_optimal, progress=progress.log_line,
    )  # fmt: skip
    row = summary["row"]
    progress.log_line(f"done: initial GRP {row['initial_grp']:.3f}, global GRP {row['global_grp']:.3f}")
    summary["train_seconds_this_process"] = time.perf_counter() - started
    summary["process"] = process_info()
    folder.finish(summary)
    return summary


SOURCE_ROOT = Path(__file__).resolve().parents[2]  # the checkout this package was imported from


def source_commit(root: Path = SOURCE_ROOT) -> dict:
    """The git commit of the source tree at ``root`` and whether its tracked files differ
    from it (``tree_modified``), so that a kept result names the code that made it; {} where
    ``root`` is not the top of a git checkout (an installed copy, or one inside another
    repository, whose commit would not be this code's)."""
    git = lambda *args: subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30, check=True
    ).stdout.strip()
    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != Path(root).resolve():
            return {}
        return {
            "commit": git("rev-parse", "HEAD"),
            "tree_modified": git("status", "--porcelain", "-uno") != "",
        }
    except (OSError, subprocess.SubprocessError):
        return {}


def process_info() -> dict:
    """Where and with what a run executed: its process, host, CPU (model, cores, widest
    vector instruction set), ``XLA_FLAGS``, the Python, JAX, jaxlib, NumPy, flax and optax
    versions, the JAX backend, the source commit (``source_commit``), and (in a Ray worker)
    its Ray node. The CPU's instruction set and XLA_FLAGS are there because XLA's float
    results depend on them: the same config and seed give the same numbers only where these
    agree. In the summary, not the config: a run resumed under a newer JAX is the same
    experiment; the commit is that of the process that finished it."""
    versions = {
        name: importlib.metadata.version(name) for name in ("jax", "jaxlib", "numpy", "flax", "optax")
    }
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_isa": cpu_vector_isa(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        **versions,
        **source_commit(),
    }
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        context = ray.get_runtime_context()
        info |= {"ray_node": context.get_node_id(), "ray_worker": context.get_worker_id()}
    return info
