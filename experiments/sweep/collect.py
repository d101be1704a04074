"""Gather the small results of finished runs into one results folder that can be kept in
the repository (no call files, no checkpoints):

    python -m experiments.sweep.collect SRC [SRC ...] --into results/reproduction

Each finished run under a SRC folder (a sweep's ``--out``) is copied with its config,
summary, curves, best-agent heatmaps and log, under its current folder name; the grids of
the sources' sweep.json are merged and results.csv is written for all of them. Then
``python -m experiments.report DIR`` rebuilds the figures and the report from DIR alone,
and ``python -m experiments.sweep --preset P --out DIR`` runs what of P is not there yet.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import config_changes
from experiments.sweep.folder import RunFolder, SweepFolder, run_slug


def collect(sources: list[Path], into: Path) -> list[str]:
    """Copy every finished run of ``sources`` into ``into``; returns their folder names."""
    if into.exists() and not into.is_dir():
        raise SweepError(f"--into {into} is a file: name a folder")
    for source in sources:
        if source.is_dir() and into.exists() and into.resolve() == source.resolve():
            raise SweepError(f"--into {into} is the source {source} itself: name another folder")
    target = SweepFolder(into)
    grid = target.read_grid() or {"preset": "collected", "jobs": {}}
    # every run to copy, with its summary and config, checked before any file is written
    runs: dict[str, tuple[RunFolder, dict, dict | None]] = {}
    for source in sources:
        if not source.is_dir():
            raise SweepError(f"{source}: no such results folder")
        for name in SweepFolder(source).finished():
            run = RunFolder(source, name)
            summary, config = run.summary(), run.stored_config()
            row = summary["row"]
            slug = run_slug(row["agent"], row["map"], float(row["noise"]))
            if slug in runs:
                raise SweepError(
                    f"{runs[slug][0].path} and {run.path} are both the run {slug}: collect one of them"
                )
            kept = target.run(slug).stored_config()
            changes = [] if kept is None or config is None else config_changes(kept, config)
            if changes:
                raise SweepError(
                    f"{target.run(slug).path} holds the run {slug} of another configuration "
                    f"({'; '.join(changes)}); remove it first to replace it with {run.path}"
                )
            runs[slug] = (run, summary, config)
    into.mkdir(parents=True, exist_ok=True)
    copied = []
    for slug, (run, summary, config) in runs.items():
        row = summary["row"]
        run.copy_results(target.run(slug))
        if "mean_episode_length" not in row and run.n_calls:
            # a run summarised before the column existed: its call files still count its steps
            steps = sum(call.useful_steps for call in run.read_calls())
            row["mean_episode_length"] = steps / (row["episodes"] * row["seeds"])
            target.run(slug).finish(summary)
        grid["jobs"][slug] = config
        copied.append(slug)
    target.write_grid(grid)
    target.write_table(target.rows(list(grid["jobs"])))
    target.write_seed_table(list(grid["jobs"]))
    return copied


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m experiments.sweep.collect", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("sources", nargs="+", type=Path, help="results folders of sweeps")
    parser.add_argument("--into", type=Path, required=True, help="the folder to keep")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    copied = collect(args.sources, args.into)
    print(f"{len(copied)} runs in {args.into}: {', '.join(copied)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
