"""When and how often each seed of a run reached the goal, from its call files.

    python -m experiments.goal_episodes RUN_FOLDER [RUN_FOLDER ...] [--json-dir DIR]

The per-episode records of a finished run (its ``call-*.npz``, not kept in ``results/``)
say how every training episode ended and where it started. Per seed: the goal episodes,
those from the original start states (the start line; ``region`` < the number of original
states), the first goal episode and the first from the start line (1-based episode
numbers, None where there was none); and per tenth of training, the share of its episodes
that ended at the goal, in a crash, at the step cap or beyond the speed bound, and their
mean length (a policy that learned to run out the clock shows as the step cap's share).
``--json-dir`` writes one ``<run>.json`` each, the small record that ``results/`` keeps of it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import job_from_record, run_identity
from racetrack_jax import GOAL_REACHED, OUTCOME_NAMES, RUNNING, load_track

STRETCHES = 10  # equal stretches of training in the outcome shares: tenths


def episode_tables(folder: RunFolder, *names: str) -> dict[str, np.ndarray]:
    """Per-episode records of every seed, each [S, episodes] in episode order, from one
    pass over the call files."""
    parts = {name: [] for name in names}
    for i in range(folder.n_calls):
        records = folder.read_call(i).records
        for name in names:
            block = np.asarray(records[name])  # [blocks, S, L]
            parts[name].append(block.transpose(1, 0, 2).reshape(block.shape[1], -1))
    if folder.n_calls == 0:
        raise SweepError(f"{folder.path} has no call files: its per-episode records are gone")
    return {name: np.concatenate(blocks, 1) for name, blocks in parts.items()}


def _first(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) + 1 if hits.size else None


def outcome_shares(outcome: np.ndarray, length: np.ndarray, parts: int = STRETCHES) -> dict:
    """Per outcome but "running" (its name with "_" for spaces) and per seed, the share of the
    episodes of each of ``parts`` equal stretches of training that ended so, and their mean
    length (``mean_length``); ``outcome`` and ``length`` are [S, episodes]."""
    stretches = np.array_split(np.arange(outcome.shape[1]), parts)
    per = lambda values: [[round(float(np.mean(v[idx])), 4) for idx in stretches] for v in values]
    shares = {
        name.replace(" ", "_"): per(outcome == code)
        for code, name in enumerate(OUTCOME_NAMES)
        if code != RUNNING
    }
    return shares | {"mean_length": per(length)}


def goal_episodes(folder: RunFolder) -> dict:
    """The run's goal episodes per seed (``goal``, ``goal_from_start``, ``first_goal``,
    ``first_goal_from_start``), with the run's agent, map, noise, seeds and episodes."""
    stored = folder.stored_config()
    if stored is None:
        raise SweepError(f"{folder.path} has no config.json: not a run folder")
    job = job_from_record(stored)
    cfg = job.config
    tables = episode_tables(folder, "outcome", "region", "length")
    outcome, region = tables["outcome"], tables["region"]
    if outcome.shape[1] != cfg.episodes:
        raise SweepError(
            f"{folder.path} holds {outcome.shape[1]} of its {cfg.episodes} episodes: run it to the end first"
        )
    track = load_track(cfg.map)
    n_orig = len(cfg.original_cells(track))
    goal = outcome == GOAL_REACHED
    from_start = goal & (region < n_orig)
    return run_identity(folder.slug, job) | {
        "goal": [int(g.sum()) for g in goal],
        "goal_from_start": [int(g.sum()) for g in from_start],
        "first_goal": [_first(g) for g in goal],
        "first_goal_from_start": [_first(g) for g in from_start],
        "tenths": outcome_shares(outcome, tables["length"]),
    }


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.goal_episodes", allow_abbrev=False)
    parser.add_argument("runs", type=Path, nargs="+", help="run folders with their call files")
    parser.add_argument("--json-dir", type=Path, help="write <run>.json into this folder")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.json_dir is not None and args.json_dir.exists() and not args.json_dir.is_dir():
        raise SweepError(f"--json-dir {args.json_dir} is a file: name a folder")
    records = []
    for path in args.runs:
        if not path.is_dir():
            raise SweepError(f"{path} is not a folder")
        records.append(goal_episodes(RunFolder(path.parent, path.name)))
    for r in records:
        print(
            f"{r['agent']:<30} {r['map']:<14} seeds {r['seeds']}: goal episodes {r['goal']} "
            f"(from the start line {r['goal_from_start']}), first {r['first_goal']} "
            f"(from the start line {r['first_goal_from_start']}); step-cap share by tenth, mean over "
            f"seeds: {np.round(np.mean(r['tenths']['step_cap'], 0), 2).tolist()}"
        )
        if args.json_dir is not None:
            args.json_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(args.json_dir / f"{r['run']}.json", r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
