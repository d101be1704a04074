"""Each run's best snapshot, start cell by start cell: the reading of a "best initial GRP"
as the best start cell's instead of the mean over the start line.

    python -m experiments.start_cells RESULTS_FOLDER [--map NAME] [--json OUT]

A finished run keeps its best snapshot's GRP at rest per cell (``best.npz``'s
``global_grp``, from the final evaluation); the run's initial GRP is its mean over the
map's start cells. This lists, per run, every start cell's GRP, their mean (the run's
``initial_grp``, checked) and their maximum, beside the optimum per start cell
(``dsmc.optimal`` at the run's settings). No training, no policy: the committed files only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import dsmc
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json, check_json_target
from experiments.sweep.folder import SweepFolder
from experiments.sweep.presets import job_from_record, run_identity
from racetrack_jax import Racetrack, load_track


def start_cell_values(folder: SweepFolder, map_name: str | None = None) -> list[dict]:
    """Per finished run (of ``map_name``, default all): its start cells' GRP under the best
    snapshot, their mean and maximum, and the optimum per start cell."""
    rows, optima = [], {}
    for slug in folder.finished():
        run = folder.run(slug)
        job = job_from_record(run.stored_config())
        if map_name is not None and job.map != map_name:
            continue
        best = run.read_best()
        if best is None or run.summary()["row"]["prop"] != "grp":
            continue
        env = Racetrack(load_track(job.map))
        cells = env.track.start_cells
        grp = best["global_grp"][cells[:, 0], cells[:, 1]].astype(float)
        params = job.config.env_params.replace(random_start=False)
        if (job.map, params) not in optima:
            optimum = dsmc.optimal(env, params)
            optima[job.map, params] = np.asarray(optimum.grp_at(cells, np.zeros_like(cells)), float)
        row = run.summary()["row"]
        rows.append(
            run_identity(slug, job)
            | {
                "start_cells": cells.tolist(),
                "grp": grp.round(6).tolist(),
                "mean": float(grp.mean()),
                "max": float(grp.max()),
                "initial_grp": row["initial_grp"],
                "optimal": optima[job.map, params].round(6).tolist(),
            }
        )
    return rows


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.start_cells", allow_abbrev=False)
    parser.add_argument("folder", type=Path, help="a results folder (holding run folders)")
    parser.add_argument("--map", help="only the runs of this map")
    parser.add_argument("--json", type=Path, help="write the rows to this file")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not args.folder.is_dir():
        raise SweepError(f"{args.folder} is not a folder")
    check_json_target(args.json)
    rows = start_cell_values(SweepFolder(args.folder), args.map)
    for r in rows:
        cells = " ".join(f"{g:.3f}" for g in r["grp"])
        best = " ".join(f"{g:.3f}" for g in r["optimal"])
        print(
            f"{r['agent']:<28} {r['map']:<14} noise {r['noise']:<5} cells {cells}  mean {r['mean']:.3f}  max {r['max']:.3f}  (optimal {best})"
        )
    if args.json is not None:
        atomic_write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
