"""What holds a finished run back, from its kept curves (``curves.npz``: every snapshot's
exact initial GRP per seed, E(J_O) per block) and its summary's optimum: per seed, the best
snapshot as a share of the optimum, when the start line first passes 0.5 of the optimum,
whether the best came in the last tenth of training (still rising), and how far the policy
falls back after it first passed 0.5 (the last tenth's mean, the share of later snapshots
under a quarter of the optimum):

    python -m experiments.esr_diagnosis results/reproduction [--agents A,B] [--maps M,N] [--json FILE] [--figure FILE.png]

``--figure`` draws every seed's snapshots (share of the optimum) per run, with lines at
0.5 and 0.95 of the optimum. It reads what ``collect`` keeps, so it runs on the committed
results alone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from experiments import figures
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json, check_json_target
from experiments.sweep.folder import SweepFolder

HALF, QUARTER = 0.5, 0.25  # shares of the optimum


def _first(episodes: np.ndarray, hit: np.ndarray) -> int | None:
    return int(episodes[np.argmax(hit)]) if hit.any() else None


def seed_record(episodes: np.ndarray, grp: np.ndarray, optimum: float) -> dict:
    """One seed's diagnosis from its snapshots' initial GRP ``grp`` [snapshots] at
    ``episodes`` (NaN where the seed diverged)."""
    share = grp / optimum
    tail = max(1, len(share) // 10)  # the last tenth of the snapshots
    best = int(np.nanargmax(share)) if np.isfinite(share).any() else 0
    first_half = _first(episodes, share >= HALF)
    after = share[episodes > first_half] if first_half is not None else share[:0]
    return {
        "best_share": float(np.nanmax(share)) if np.isfinite(share).any() else float("nan"),
        "best_episode": int(episodes[best]),
        "first_half_episode": first_half,
        "first_positive_episode": _first(episodes, share >= 0.01),
        "best_in_last_tenth": bool(best >= len(share) - tail),
        "last_tenth_mean_share": float(np.nanmean(share[-tail:])),
        "after_half_below_quarter": float((after < QUARTER).mean()) if len(after) else None,
    }


def diagnose(folder: Path, agents: list[str] | None = None, maps: list[str] | None = None) -> list[dict]:
    """One record per finished run of ``folder`` (of the agent types ``agents`` on the maps
    ``maps``, default all) that keeps its curves: agent, map, noise, optimum, each seed's ``seed_record``,
    the seeds' numbers and its snapshots' shares of the optimum (``shares`` [T, S] at
    ``snapshot_episodes``); a run with ``snapshot_average`` k > 1 gives two, each
    snapshot's own (``snapshot_average`` 1) and the averaged ones (k)."""
    sweep = SweepFolder(folder)
    out = []
    for name in sweep.finished():
        run = sweep.run(name)
        row, curves = run.summary()["row"], run.read_curves()
        optimum = float(row.get("optimal_initial_grp", float("nan")))
        if curves is None or "snapshot_initial_grp" not in curves or not optimum > 0:
            continue
        if (agents is not None and row["agent"] not in agents) or (
            maps is not None and row["map"] not in maps
        ):
            continue
        episodes = np.asarray(curves["snapshot_episode"])
        first = int((run.stored_config() or {}).get("first_seed", 0))  # no config: seeds from 0
        averaged = int(row.get("snapshot_average", 1))
        # an averaging run's curve is of its averaged snapshots; each one's own is beside it
        kinds = [("snapshot_initial_grp_single", 1)] if "snapshot_initial_grp_single" in curves else []
        for key, average in kinds + [("snapshot_initial_grp", averaged)]:
            grp = np.asarray(curves[key])
            seeds = [seed_record(episodes, grp[:, s], optimum) for s in range(grp.shape[1])]
            out.append({"folder": str(folder), "run": name, "agent": row["agent"], "method": row.get("method"),
                        "map": row["map"], "noise": float(row["noise"]), "optimum": optimum,
                        "episodes": int(row["episodes"]), "snapshot_average": average, "seeds": seeds,
                        "seed_ids": list(range(first, first + grp.shape[1])),
                        "snapshot_episodes": episodes.tolist(), "shares": (grp / optimum).round(4).tolist()})  # fmt: skip
    if not out:
        which = "" if agents is None else f" of the agent types {', '.join(agents)}"
        which += "" if maps is None else f" on the maps {', '.join(maps)}"
        raise SweepError(f"{folder} holds no finished run{which} with its curves and optimum")
    return out


def label(record: dict) -> str:
    """The record's agent type and folder, and its window where its snapshots are averaged."""
    k = record.get("snapshot_average", 1)
    return f"{record['agent']}{f', averaged over {k}' if k > 1 else ''} ({Path(record['folder']).name})"


def figure(records: list[dict]):
    """Every seed's snapshots per run (``figures.every_seed``), in the records' order."""
    runs = [
        figures.SeedCurves(
            label(r),
            np.asarray(r["snapshot_episodes"]),
            np.asarray(r["shares"]),
            tuple(r["seed_ids"]),
        )
        for r in records
    ]
    maps = ", ".join(dict.fromkeys(f"{r['map']} (noise {r['noise']:g})" for r in records))
    return figures.every_seed(
        runs, f"exact initial GRP of every snapshot, each seed, {maps}", "share of the optimum", (HALF, 0.95)
    )


def _cell(values: list, fmt: str) -> str:
    return " / ".join("-" if v is None else fmt.format(v) for v in values)


def table(records: list[dict]) -> str:
    """A markdown table, one line per run, each seed's figures in seed order."""
    lines = [
        "| map | noise | agent (folder) | best (share of optimum) | first >= 0.5 (episode) | best in last tenth | "
        "last-tenth mean | after 0.5: share under 0.25 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(records, key=lambda r: (r["map"], r["noise"], r["agent"])):
        s = r["seeds"]
        lines.append(
            f"| {r['map']} | {r['noise']:g} | {label(r)} | "
            f"{_cell([x['best_share'] for x in s], '{:.2f}')} | "
            f"{_cell([x['first_half_episode'] for x in s], '{:,}')} | "
            f"{_cell(['yes' if x['best_in_last_tenth'] else 'no' for x in s], '{}')} | "
            f"{_cell([x['last_tenth_mean_share'] for x in s], '{:.2f}')} | "
            f"{_cell([x['after_half_below_quarter'] for x in s], '{:.2f}')} |"
        )
    return "\n".join(lines)


def _median_range(values: list[float], fmt: str) -> str:
    if not values:
        return "-"
    return f"{fmt.format(np.median(values))} ({fmt.format(min(values))}-{fmt.format(max(values))})"


def _median_of(seeds: list[dict], key: str) -> str:
    return f"{np.median([s[key] for s in seeds]):.2f}" if seeds else "-"


def map_summary(records: list[dict]) -> str:
    """A markdown table, one line per map and noise, over the seeds of the ESR runs
    (method eidp or eprp; each snapshot's own scores, the thesis's protocol): how many pass 0.5 of the optimum, when (median and range), how
    many of those have their best in the last tenth, the share of later snapshots under
    0.25 (median and range, over the seeds with a later snapshot), and the passing seeds' median
    last-tenth mean and best (all as shares of the optimum); "-" where no seed passes."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        if r.get("method") in ("eidp", "eprp") and r.get("snapshot_average", 1) == 1:
            groups.setdefault((r["map"], r["noise"]), []).extend(r["seeds"])
    lines = [
        "| map (noise) | ESR seeds | seeds that pass 0.5 | first pass: median (range) | of those, best in the "
        "last tenth | after the pass, share under 0.25: median (range) | their last-tenth mean: median | their best: median |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (map_name, noise), seeds in sorted(groups.items()):
        passed = [s for s in seeds if s["first_half_episode"] is not None]
        fall_back = [s["after_half_below_quarter"] for s in passed]
        lines.append(
            f"| {map_name} ({noise:g}) | {len(seeds)} | {len(passed)} | "
            f"{_median_range([s['first_half_episode'] for s in passed], '{:,.0f}')} | "
            f"{sum(s['best_in_last_tenth'] for s in passed)} of {len(passed)} | "
            f"{_median_range([f for f in fall_back if f is not None], '{:.2f}')} | "
            f"{_median_of(passed, 'last_tenth_mean_share')} | {_median_of(passed, 'best_share')} |"
        )
    return "\n".join(lines)


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m experiments.esr_diagnosis", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument(
        "folders", nargs="+", type=Path, help="results folders (a sweep's --out, or a kept one)"
    )
    parser.add_argument("--agents", help="comma-separated agent types: only their runs (default: all)")
    parser.add_argument("--maps", help="comma-separated map names: only their runs (default: all)")
    parser.add_argument("--json", type=Path, help="also write the records to this file")
    parser.add_argument(
        "--figure", type=Path, help="also draw every seed of every run into this .png (and .pdf)"
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    check_json_target(args.json)
    if args.figure is not None and (args.figure.suffix != ".png" or not args.figure.parent.is_dir()):
        raise SweepError(f"--figure {args.figure}: a .png file in an existing folder")
    agents, maps = (
        [a.strip() for a in names.split(",")] if names is not None else None
        for names in (args.agents, args.maps)
    )
    records = [r for folder in args.folders for r in diagnose(folder, agents, maps)]
    print(table(records))
    if any(r.get("method") in ("eidp", "eprp") for r in records):
        print()
        print(map_summary(records))
    if args.json is not None:
        atomic_write_json(args.json, records)
    if args.figure is not None:
        figures.save(figure(records), args.figure.parent, args.figure.stem)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
