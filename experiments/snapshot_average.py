"""What averaging the stored parameters over nearby snapshots does to a finished run's
policies, from its call files (``RunConfig.snapshot_average``, applied after the fact):

    python -m experiments.snapshot_average RUN_FOLDER [RUN_FOLDER ...] [--average 1,3,10] [--json FILE]

For each window k of ``--average``, every snapshot's policy is that of the mean of the
parameters stored at it and the k - 1 snapshots before it (k = 1: the snapshot's own, the
thesis's protocol), evaluated exactly from the start states, as the final evaluation
does. Per run and k: each seed's best as a share of the run's optimum, the median seed,
each seed's mean over its last 10 snapshots, and its first snapshot at 0.5 of the optimum.
Training is not repeated, so every window scores the same run. The call files are not
kept in ``results/``; ``--json`` writes the small record that is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from dsmc.esr import Run, policy_template
from experiments.evaluate import score_snapshots, snapshot_curve
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json, check_json_target
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import job_from_record, run_identity

LAST = 10  # the last snapshots whose mean shows whether a policy stays


def window_record(episodes: list[int], grp: np.ndarray, optimum: float, average: int) -> dict:
    """One window's figures from the snapshots' initial GRP ``grp`` [snapshots, seeds]."""
    share = grp / optimum
    reached = share >= 0.5
    first = [int(episodes[np.argmax(r)]) if r.any() else None for r in reached.T]
    best = np.nanmax(share, 0)
    return {
        "average": average,
        "best_share": best.round(4).tolist(),
        "median_seed_share": float(np.round(np.nanmedian(best), 4)),
        "last_mean_share": np.nanmean(share[-LAST:], 0).round(4).tolist(),
        "first_half_episode": first,
        "shares": share.round(4).tolist(),
    }


def averaged_run(folder: RunFolder, windows: list[int]) -> dict:
    """The run's agent, map, noise, seeds, optimum and snapshot episodes, and one
    ``window_record`` per window."""
    stored, summary = folder.stored_config(), folder.summary()
    if stored is None or summary is None:
        raise SweepError(f"{folder.path} is no finished run (a config.json and a summary.json)")
    optimum = float(summary["row"].get("optimal_initial_grp", float("nan")))
    if not optimum > 0:
        raise SweepError(f"{folder.path}'s summary has no optimum (optimal_initial_grp): nothing to share of")
    job = job_from_record(stored)
    cfg = job.config
    run = Run(cfg)
    if folder.n_calls != len(run.plan()):
        raise SweepError(f"{folder.path} holds {folder.n_calls} of its {len(run.plan())} call files")
    healthy = folder.healthy_seeds(cfg.first_seed, cfg.seeds)
    template = policy_template(run.learner)
    records, episodes = [], []
    for k in windows:
        scores, _ = score_snapshots(run, folder, template, healthy, "exact", jax.random.key(1), average=k)
        episodes, grp = snapshot_curve(scores, cfg.seeds)
        records.append(window_record(episodes, grp, optimum, k))
    return run_identity(folder.slug, job) | {
        "optimum": optimum,
        "snapshot_episodes": episodes,
        "windows": records,
    }


def _windows(text: str) -> list[int]:
    try:
        windows = [int(w) for w in text.split(",")]
    except ValueError:
        windows = []
    if not windows or min(windows) < 1 or len(set(windows)) != len(windows):
        raise SweepError(
            f"--average {text!r}: distinct whole numbers of snapshots, at least 1, comma-separated"
        )
    return windows


def table(records: list[dict]) -> str:
    cell = lambda values, fmt: " / ".join("-" if v is None else fmt.format(v) for v in values)
    lines = [
        "| run | average over | each seed's best (share of optimum) | median seed | last 10 snapshots' mean | first at 0.5 |",
        "|---|---|---|---|---|---|",
    ]
    for r in records:
        for w in r["windows"]:
            lines.append(
                f"| {r['agent']} ({r['map']}) | {w['average']} | {cell(w['best_share'], '{:.2f}')} | "
                f"{w['median_seed_share']:.2f} | {cell(w['last_mean_share'], '{:.2f}')} | "
                f"{cell(w['first_half_episode'], '{:,}')} |"
            )
    return "\n".join(lines)


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.snapshot_average", allow_abbrev=False,
                                     description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("runs", type=Path, nargs="+", help="finished run folders with their call files")
    parser.add_argument(
        "--average", default="1,3,10", help="windows in snapshots, comma-separated (default 1,3,10)"
    )
    parser.add_argument("--json", type=Path, help="write the records to this file")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    windows = _windows(args.average)
    check_json_target(args.json)
    if missing := [str(p) for p in args.runs if not p.is_dir()]:
        raise SweepError(f"not a folder: {', '.join(missing)}")
    records = [averaged_run(RunFolder(p.parent, p.name), windows) for p in args.runs]
    print(table(records))
    if args.json is not None:
        atomic_write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
