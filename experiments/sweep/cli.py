"""The sweep's command line (``--help`` lists the options); ``python -m experiments.sweep``
(``experiments.sweep.__main__``) runs it with the report at its end."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Callable
from pathlib import Path

from dsmc.esr import learner_memory, records_memory
from experiments import sweep as package
from experiments.sweep.budget import check_memory, estimate, print_estimate, sharing_factor, space_memory
from experiments.sweep.calibration import Calibration
from experiments.sweep.cores import load_average
from experiments.sweep.errors import SweepError
from experiments.sweep.executors import LocalExecutor, RayExecutor, default_jobs
from experiments.sweep.files import config_changes
from experiments.sweep.folder import SweepFolder
from experiments.sweep.lock import FolderLock
from experiments.sweep.presets import Job, build_jobs, job_record, load_preset, preset_names, select_agents
from experiments.sweep.runner import run_job

DESCRIPTION = package.__doc__.split("\n\nModules:")[0]


def parse_args(argv):
    parser = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="python -m experiments.sweep",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--preset",
        default="quick",
        help=f"preset name ({', '.join(preset_names())}) or a .toml file (default quick)",
    )
    parser.add_argument(
        "--maps", help="comma-separated maps, each optionally NAME:NOISE (default: the preset's)"
    )
    parser.add_argument(
        "--agents",
        help="comma-separated agent type names of the preset to run (default: all; the results table "
        "still lists every finished run of --out)",
    )
    parser.add_argument("--seeds", type=int, help="seeds per agent type and map (default: the preset's)")
    parser.add_argument("--episodes", type=int, help="training episodes per run (default: the preset's)")
    parser.add_argument(
        "--first-seed",
        type=int,
        help="the runs train seeds FIRST_SEED .. FIRST_SEED + seeds - 1 (default: the preset's, 0), "
        "so that batches of seeds run apart, each into its own --out",
    )
    parser.add_argument("--out", type=Path, default=Path("runs"), help="results folder (default runs/)")
    parser.add_argument(
        "--dry-run", action="store_true", help="print the grid and a measured cost estimate, run nothing"
    )
    parser.add_argument(
        "--final-eval",
        choices=("exact", "smc"),
        default="exact",
        help="engine of the final evaluation (default exact)",
    )
    parser.add_argument("--no-report", action="store_true", help="skip building the report at the end")
    parser.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: on this machine, --jobs runs at once (each in its own process when more than one); "
        "ray: one Ray task per run (pip install .[ray])",
    )
    parser.add_argument(
        "--address", help="Ray cluster address (default: connect to a running cluster, 'auto')"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="local: runs at once, each in its own process (default: one per core this process may use, "
        "1 on an accelerator)",
    )
    parser.add_argument(
        "--restart-run",
        action="append",
        metavar="RUN",
        help="discard the partial state of run folder RUN (repeatable) and run it afresh",
    )
    parser.add_argument(
        "--shard-seeds",
        action="store_true",
        help="lay each run's seed axis over all local JAX devices (when they divide the seeds)",
    )
    args = parser.parse_args(argv)
    if args.seeds is not None and args.seeds < 1:
        parser.error("--seeds must be at least 1")
    if args.first_seed is not None and args.first_seed < 0:
        parser.error("--first-seed must be at least 0")
    if args.episodes is not None and args.episodes < 1:
        parser.error("--episodes must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        parser.error("--jobs must be at least 1")
    if args.address is not None and args.executor != "ray":
        parser.error("--address is the Ray cluster's address: use it with --executor ray")
    return args


def check_out(out: Path) -> None:
    """The results folder must be a folder this process can write."""
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise SweepError(f"--out {out} cannot be written: {err.strerror}") from None


def main(argv=None, report: Callable[[Path], Path] | None = None) -> int:
    """Run the grid; then, unless ``--no-report``, ``report`` builds the results folder's
    report (``experiments.report.build_report``, which the entry point passes: the report
    reads the sweep's folders, so the sweep does not import it). 0, 2 (an ``error:`` line)
    or 130 (stopped)."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        preset = load_preset(args.preset)
        maps = args.maps.split(",") if args.maps else None
        jobs = build_jobs(preset, maps, args.seeds, args.episodes)
        if not jobs:
            raise SweepError(f"no agent of preset {args.preset} runs on the maps {args.maps}")
        if args.agents is not None:
            jobs = select_agents(jobs, args.agents.split(","))
        placed = {"shard_seeds": True} if args.shard_seeds else {}
        placed |= {"first_seed": args.first_seed} if args.first_seed is not None else {}
        if placed:
            jobs = [dataclasses.replace(j, config=dataclasses.replace(j.config, **placed)) for j in jobs]
        grid = {"preset": args.preset, "jobs": {j.slug: job_record(j) for j in jobs}}
        memory = [learner_memory(j.config) + records_memory(j.config) for j in jobs]
        space = [space_memory(j, args.final_eval) for j in jobs]
        check_memory(jobs, memory, space)
        if args.dry_run:
            load = load_average()  # before this process measures anything
            costs = estimate(jobs, args.out, args.final_eval, Calibration.here())
            at_once = min(len(jobs), 1 if args.executor == "ray" else args.jobs or default_jobs(len(jobs)))
            probed = [(c, j) for c, j in zip(costs, jobs, strict=True) if c.basis.startswith("probe")]
            costliest = max(probed, key=lambda pair: pair[0].likely)[1] if probed else None
            factor = sharing_factor(costliest, at_once) if at_once > 1 and costliest else 1.0
            print_estimate(jobs, costs, memory, space, at_once, factor, load)
            return 0
        check_out(args.out)
        with FolderLock(args.out):
            rows = run_grid(args, jobs, grid)
    except SweepError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nstopped: run the same command again to resume from the last finished call", file=sys.stderr)
        return 130
    if report is not None and not args.no_report:
        try:
            path = report(args.out)
        except SweepError as err:  # the report's errors are SweepErrors too
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(f"report: {path}")
    print(f"results: {SweepFolder(args.out).table} ({len(rows)} runs)")
    return 0


def run_grid(args, jobs: list[Job], grid: dict) -> list[dict]:
    """Record the grid in sweep.json, run what is not finished, and write the table of every
    finished run in the folder (the caller holds the folder's lock)."""
    sweep = SweepFolder(args.out)
    for slug in args.restart_run or ():
        if slug not in grid["jobs"]:
            raise SweepError(f"--restart-run {slug}: no such run in this grid ({', '.join(grid['jobs'])})")
        sweep.run(slug).discard(keep_config=False)
    stored = sweep.read_grid()
    if stored is not None:
        for slug, record in grid["jobs"].items():
            # a run never started, or stopped by divergence, takes the new config
            folder = sweep.run(slug)
            if slug not in stored.get("jobs", {}) or folder.diverged or not folder.started:
                continue
            # a changed track is named by the runner, with both contents
            changes = config_changes(stored["jobs"][slug], record, ignore=("track_sha1",))
            if changes:
                raise SweepError(
                    f"{args.out} holds results of a different config for {slug} ({'; '.join(changes)}); "
                    f"run again with --restart-run {slug} to discard that run, or use another --out"
                )
        grid["jobs"] = {**stored.get("jobs", {}), **grid["jobs"]}
    sweep.write_grid(grid)
    order = list(grid["jobs"])
    executor = (
        RayExecutor(args.address)
        if args.executor == "ray"
        else LocalExecutor(args.jobs or default_jobs(len(jobs)))
    )
    try:
        executor.map(run_job, jobs, args.out, args.final_eval)
    finally:  # the finished runs are in the table even when a later one fails
        rows = sweep.rows(order)
        sweep.write_table(rows)
        sweep.write_seed_table(order)
    return rows
