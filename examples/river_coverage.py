"""Figure 5.1's reading in numbers: where on river-deadend a run's best policy is safe and
where its training went.

    python examples/river_coverage.py RUN_FOLDER [RUN_FOLDER ...] [--json FILE]

For each finished river-deadend run (its ``best.npz``: the best snapshot's global GRP per
cell and the states its training considered per cell), two partitions of the free cells:
the map's halves (columns left of the start line's centre column 31, that column, right of
it) and the cells where the policy is safe (global GRP at least 0.5) or not. For each part:
its free cells, their mean global GRP, and its share of the considered states. The
thesis's Figure 5.1 (section 5.1) shows EID-G from the start line safe only on one side,
its training concentrated there.
"""

import argparse
from pathlib import Path

import numpy as np

from experiments.sweep.errors import SweepError
from experiments.sweep.files import atomic_write_json, check_json_target
from racetrack_jax import load_track

CENTRE = 31  # river-deadend's middle column (63 wide; the start line spans 29-33)


def coverage(run: Path) -> dict:
    """The record of one run folder (the module's docstring): {"halves": {part: ...},
    "safety": {part: ...}}."""
    best = np.load(run / "best.npz")
    grp, considered = best["global_grp"], best["considered"]
    track = load_track("river-deadend")
    free = np.zeros(grp.shape, bool)
    free[tuple(np.asarray(track.free_cells).T)] = True
    cols = np.broadcast_to(np.arange(grp.shape[1]), grp.shape)
    partitions = {
        "halves": {"left": cols < CENTRE, "centre": cols == CENTRE, "right": cols > CENTRE},
        "safety": {"safe": grp >= 0.5, "unsafe": grp < 0.5},
    }
    record = {}
    for partition, parts in partitions.items():
        record[partition] = {}
        for name, part in parts.items():
            cells = free & part
            record[partition][name] = {
                "free_cells": int(cells.sum()),
                "mean_global_grp": float(grp[cells].mean()) if cells.any() else float("nan"),
                "considered_share": float(considered[cells].sum() / considered[free].sum()),
            }
    return record


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    parser.add_argument("runs", type=Path, nargs="+", help="finished river-deadend run folders")
    parser.add_argument("--json", type=Path, help="write the records here too")
    args = parser.parse_args(argv)
    try:
        check_json_target(args.json)
    except SweepError as err:
        parser.error(str(err))
    for run in args.runs:
        if not (run / "best.npz").is_file():
            parser.error(f"{run} holds no best.npz: name a finished run's folder")
    records = {run.name: coverage(run) for run in args.runs}
    for name, record in records.items():
        for partition, parts in record.items():
            text = ", ".join(
                f"{part} {r['free_cells']} cells, {r['mean_global_grp']:.3f} GRP, {r['considered_share']:.2f} of considered"
                for part, r in parts.items()
            )
            print(f"{name} {partition}: {text}")
    if args.json:
        atomic_write_json(args.json, records)


if __name__ == "__main__":
    main()
