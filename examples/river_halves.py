"""Figure 5.1's reading in numbers: where on river-deadend a run's best policy is safe and
where its training went, by half of the map.

    python examples/river_halves.py RUN_FOLDER [RUN_FOLDER ...] [--json FILE]

For each finished river-deadend run (its ``best.npz``: the best snapshot's global GRP per
cell and the states its training considered per cell) and each half of the map (columns
left of the start line's centre column 31, that column, right of it): the free cells, their
mean global GRP, and the half's share of the considered states. The thesis's Figure 5.1
(section 5.1) shows EID-G from the start line safe only on one side, its training
concentrated there.
"""

import argparse
import json
from pathlib import Path

import numpy as np

from racetrack_jax import load_track

CENTRE = 31  # river-deadend's middle column (63 wide; the start line spans 29-33)


def halves(run: Path) -> dict:
    """The halves' record of one run folder (the module's docstring)."""
    best = np.load(run / "best.npz")
    grp, considered = best["global_grp"], best["considered"]
    track = load_track("river-deadend")
    free = np.zeros(grp.shape, bool)
    free[tuple(np.asarray(track.free_cells).T)] = True
    cols = np.broadcast_to(np.arange(grp.shape[1]), grp.shape)
    record = {}
    for name, side in (("left", cols < CENTRE), ("centre", cols == CENTRE), ("right", cols > CENTRE)):
        cells = free & side
        record[name] = {
            "free_cells": int(cells.sum()),
            "mean_global_grp": float(grp[cells].mean()),
            "considered_share": float(considered[cells].sum() / considered[free].sum()),
        }
    return record


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    parser.add_argument("runs", type=Path, nargs="+", help="finished river-deadend run folders")
    parser.add_argument("--json", type=Path, help="write the records here too")
    args = parser.parse_args(argv)
    records = {run.name: halves(run) for run in args.runs}
    for name, record in records.items():
        sides = ", ".join(
            f"{side} {r['mean_global_grp']:.3f} GRP / {r['considered_share']:.2f} of considered"
            for side, r in record.items()
        )
        print(f"{name}: {sides}")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")


if __name__ == "__main__":
    main()
