"""What a learner of the discounted return can reach from the start line: per map and
setting of a results folder's runs, the maximum initial GRP (``dsmc.optimal``'s
``grp``, the optimum the runs' shares are of) beside the initial GRP of the policy that
maximises the expected discounted return (``return_policy``), the objective DQN and PPO
train for at the runs' rewards and discount.

    python -m experiments.ceilings RESULTS_FOLDER [RESULTS_FOLDER ...] [--discounts 0.995,0.999] [--json OUT]

The two optima differ: at gamma < 1 the return-optimal policy drives faster than the safest
one and crashes more (section 2.4's rewards give a crash -20 and the goal 100). Its GRP is
the most a learner can reach that converges to what it is trained for, so "95% of the
optimum" (issue 34) is within reach of such a learner only where this share is above 0.95.
Exact, from rest at each start cell, a fresh episode of max_steps steps; no training.
``--discounts`` adds rows for the same settings at other discounts: how far a learner trained
with a larger gamma (``DQNConfig.gamma``) could come: the goal's reward then loses less to
the steps taken to reach it, so the return-optimal policy trades less safety for speed.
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
from experiments.sweep.presets import job_from_record
from racetrack_jax import Racetrack, load_track


def _start_line_mean(values) -> float:
    """The mean over the start cells: the initial value under the uniform start."""
    return float(np.asarray(values).mean())


def ceiling(map_name: str, params) -> dict:
    """The start line's mean GRP and return under the GRP-optimal and the return-optimal
    policies of ``map_name`` at ``params`` (``racetrack_jax.EnvParams``)."""
    env = Racetrack(load_track(map_name))
    best = dsmc.optimal(env, params)
    cells = env.track.start_cells
    rest = np.zeros_like(cells)
    by_return = dsmc.exact(env, params, best.return_policy)
    by_grp = dsmc.exact(env, params, best.grp_policy)
    grp_max = _start_line_mean(best.grp_at(cells, rest))
    grp_of_return = _start_line_mean(by_return.grp_at(cells, rest))
    return {
        "map": map_name,
        "noise": float(params.noise_prob),
        "discount": float(params.discount),
        "max_initial_grp": grp_max,
        "return_optimal_initial_grp": grp_of_return,
        "return_optimal_share": grp_of_return / grp_max if grp_max > 0 else float("nan"),
        "max_initial_return": _start_line_mean(best.return_at(cells, rest)),
        "grp_optimal_initial_return": _start_line_mean(by_grp.return_at(cells, rest)),
    }


def folder_ceilings(folders: list[Path], discounts=()) -> list[dict]:
    """``ceiling`` once per (map, environment parameters) of the folders' finished runs,
    with the runs of each (``folder/run``), at the runs' discount and at each of
    ``discounts``."""
    settings: dict[tuple, list[str]] = {}
    for path in folders:
        folder = SweepFolder(path)
        for slug in folder.finished():
            job = job_from_record(folder.run(slug).stored_config())
            params = job.config.env_params.replace(random_start=False)
            settings.setdefault((job.map, params), []).append(f"{path.name}/{slug}")
    rows = []
    for (name, params), runs in settings.items():
        for discount in dict.fromkeys([float(params.discount), *discounts]):
            rows.append({**ceiling(name, params.replace(discount=discount)), "runs": runs})
    return rows


def _discounts(text: str | None) -> tuple[float, ...]:
    """``--discounts``: comma-separated numbers in (0, 1] (none when not given)."""
    if text is None:
        return ()
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(0 < v <= 1 for v in values):
        raise SweepError(f"--discounts {text!r}: numbers in (0, 1], comma-separated")
    return values


def line(r: dict) -> str:
    """One setting's ceilings as a line of text."""
    return (
        f"{r['map']:<16} noise {r['noise']:<5g} gamma {r['discount']:<5g} max initial GRP "
        f"{r['max_initial_grp']:.4f}  the return-optimal policy's {r['return_optimal_initial_grp']:.4f} "
        f"({r['return_optimal_share']:.3f} of it)  max return {r['max_initial_return']:.2f}, "
        f"the GRP-optimal policy's {r['grp_optimal_initial_return']:.2f}  ({len(r['runs'])} runs)"
    )


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.ceilings", allow_abbrev=False)
    parser.add_argument("folders", nargs="+", type=Path, help="results folders (holding run folders)")
    parser.add_argument("--json", type=Path, help="write the rows to this file")
    parser.add_argument("--discounts", help="also at these discounts (comma-separated, in (0, 1])")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if missing := [str(f) for f in args.folders if not f.is_dir()]:
        raise SweepError(f"not a folder: {', '.join(missing)}")
    check_json_target(args.json)
    rows = folder_ceilings(args.folders, _discounts(args.discounts))
    if not rows:
        raise SweepError(f"no finished run in {', '.join(map(str, args.folders))}")
    print("\n".join(map(line, rows)))
    if args.json is not None:
        atomic_write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
