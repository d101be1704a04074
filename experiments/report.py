"""Figures (PNG and PDF) and a Markdown report of a sweep's results folder.

    python -m experiments.report runs/

One section per map at a noise. Figures (drawn by ``experiments.figures``): best initial
GRP per agent type against the baselines, each seed's best beside it (thesis Figures 6.1,
6.2); initial return and variance (6.12-6.15); global GRP / return, considered-states and
pseudo heatmaps of the best snapshot (6.3-6.11); learning curves with the seeds' spread.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments import figures
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_bytes, read_table
from experiments.sweep.folder import RunFolder, SweepFolder, run_slug
from experiments.verdicts import seed_lines
from racetrack_jax import load_track


def _run_folder(out: Path, row: dict) -> RunFolder:
    return RunFolder(out, _slug(row))


def _slug(row: dict) -> str:
    return run_slug(row["agent"], row["map"], float(row["noise"]))


def section_of(row: dict) -> tuple[str, str]:
    """The report's sections: a map at one noise (the thesis's are per map, at its noise)."""
    return (row["map"], row.get("noise", ""))


def _section_name(key: tuple[str, str]) -> str:
    return f"{key[0]} (noise {key[1]})"


def _sections(rows: list[dict]) -> list[tuple[str, str]]:
    return list(dict.fromkeys(section_of(r) for r in rows))


def _seed_bests(out: Path, row: dict, column: str) -> tuple[float, ...]:
    """Each seed's best snapshot by the run's primary metric, where ``column`` is it (the
    summary's ``best_by_seed``); () otherwise."""
    primary = "initial_grp" if row.get("prop", "grp") == "grp" else "initial_return"
    summary = _run_folder(out, row).summary() if column == primary else None
    return tuple(float(v) for v in (summary or {}).get("best_by_seed", {}).values())


def _bars(out: Path, rows: list[dict], column: str, title: str, folder: Path, name: str) -> str:
    sections = [
        (
            _section_name(key),
            [
                figures.Bar(r["agent"], float(r[column]), _seed_bests(out, r, column), r["method"] == "none")
                for r in rows
                if section_of(r) == key
            ],
        )
        for key in _sections(rows)
    ]
    fig = figures.bars(sections, column.replace("_", " "), title, probability=column.endswith("grp"))
    return figures.save(fig, folder, name)


def _strategy_key(row: dict) -> tuple:
    """What the distance limit is chosen over: the section, learner, method, property and
    strategy of an agent type."""
    return (*section_of(row), row["learner"], row["method"], row["prop"], row["strategy"])


def best_limit_rows(rows: list[dict]) -> list[dict]:
    """Thesis Figures 6.x: per section and method (EIDP / EPRP, G / R, learner), one row
    per strategy, the distance limit of the best initial GRP (initial return for R;
    Appendix A.2's selection of the best-performing configuration); baselines (method none)
    and methods without pseudo states kept as they are."""
    metric = lambda r: float(r["initial_grp"] if r.get("prop", "grp") == "grp" else r["initial_return"])
    best: dict[tuple, dict] = {}
    for r in rows:
        if not r.get("strategy"):
            best[(*section_of(r), r["agent"])] = r
            continue
        key = _strategy_key(r)
        if key not in best or metric(r) > metric(best[key]):
            best[key] = r
    return [
        {**r, "agent": f"{r['method'].upper()}-{r['prop'][0].upper()} {r['strategy']} ({r['limit']})"}
        if r.get("strategy")
        else r
        for r in best.values()
    ]


def _several_limits(rows: list[dict]) -> bool:
    """Whether any strategy ran with more than one distance limit (else the best-limit
    figure would repeat the figure of every agent type)."""
    limits: dict[tuple, set] = {}
    for r in rows:
        if r.get("strategy"):
            limits.setdefault(_strategy_key(r), set()).add(r["limit"])
    return any(len(v) > 1 for v in limits.values())


def curve_panels(runs: list[tuple[str, dict]]) -> list[figures.Panel]:
    """The learning curves of the runs (label, curves.npz) as panels, each seed a column."""
    panels = {
        "return": figures.Panel("mean discounted return per block (mean over seeds, seeds' range shaded)"),
        "eval": figures.Panel("E(J_O) (solid) and psi (dashed) per U-stage"),
        "pseudo": figures.Panel("share of pseudo starts per block"),
        "frontier": figures.Panel(
            "pseudo states' goal distance: min (solid), median (dashed)", ylabel="path distance (cells)"
        ),
        "loss": figures.Panel("mean loss (solid) and max |Q| (dashed) per call", log=True),
        "grp": figures.Panel("exact initial GRP of the snapshots", ylabel="initial GRP"),
    }
    for label, c in runs:
        panels["return"].series.append(figures.Series(label, c["episode"], c["mean_return"]))
        panels["pseudo"].series.append(figures.Series(label, c["episode"], c["pseudo_share"]))
        if "e_orig" in c:
            x = c["episode"][-len(c["e_orig"]) :]
            panels["eval"].series += [
                figures.Series(label, x, c["e_orig"]),
                figures.Series(f"{label} | psi", x, c["psi"], dashed=True),
            ]
        if "frontier_pseudo" in c:  # [stages, S, 3]: min, 10th percentile, median
            x, f = c["frontier_episode"], c["frontier_pseudo"]
            panels["frontier"].series += [
                figures.Series(label, x, f[..., 0]),
                figures.Series(f"{label} | median", x, f[..., 2], dashed=True),
            ]
        if "loss" in c:
            panels["loss"].series += [
                figures.Series(label, c["call_episode"], c["loss"]),
                figures.Series(f"{label} | max |Q|", c["call_episode"], c["q_abs_max"], dashed=True),
            ]
        if "snapshot_initial_grp" in c:
            panels["grp"].series.append(
                figures.Series(label, c["snapshot_episode"], c["snapshot_initial_grp"])
            )
    return [p for p in panels.values() if p.series]


def _curves(out: Path, rows: list[dict], key: tuple[str, str], folder: Path) -> str | None:
    runs = [
        (r["agent"], c) for r in rows if section_of(r) == key and (c := _run_folder(out, r).read_curves())
    ]
    if not runs:
        return None
    fig = figures.curves(curve_panels(runs), f"learning curves, {_section_name(key)}")
    return figures.save(fig, folder, f"curves_{key[0]}_{key[1]}".replace("/", "_"))


def _heatmaps(out: Path, row: dict, folder: Path) -> list[str]:
    track = load_track(row["map"])
    maps = _run_folder(out, row).read_best()
    if maps is None:
        raise ReportError(
            f"{_run_folder(out, row).path} has no best.npz: its final evaluation did not finish"
        )
    seed = f"seed {row.get('best_seed', '?')}"
    snapshot = f"{seed}, its snapshot at episode {row.get('best_episode', '?')}"
    names = []
    for key, title, label, log, which in (
        ("global_grp", "global GRP", "GRP", False, snapshot),
        ("global_return", "global return", "return", False, snapshot),
        ("considered", "considered states", "count (log scale)", True, f"{seed}, its whole run"),
        ("pseudo_count", "pseudo initial states", "count (log scale)", True, f"{seed}, its whole run"),
    ):
        values = maps[key]
        if key == "pseudo_count" and not np.nansum(values):
            continue
        fig = figures.heatmap(
            track, values, f"{row['agent']}, {_section_name(section_of(row))}: {title}\n{which}", label,
            log=log, unit_range=key == "global_grp",
        )  # fmt: skip
        names.append(figures.save(fig, folder, f"heat_{key}_{_slug(row)}"))
    return names


class ReportError(SweepError):
    """A results folder the report cannot be built from; the message names the file."""


REQUIRED = (
    "agent",
    "map",
    "method",
    "initial_grp",
    "initial_return",
    "initial_var",
    "global_grp",
    "global_return",
)


def read_rows(out: Path) -> list[dict]:
    """The results table of ``out``, made anew from its run folders' summaries (the record
    of each run; ``results.csv`` is written from them, so a stale, truncated or hand-edited
    table is never what the report reads), checked: the columns the report draws, numbers
    where numbers belong, and at least one run."""
    if not out.is_dir():
        raise ReportError(f"{out} is no results folder: run the sweep first")
    folder = SweepFolder(out)
    try:
        grid = folder.read_grid() or {}
        rows = folder.rows(list(grid.get("jobs", {})))
    except SweepError as err:
        raise ReportError(str(err)) from None
    if not rows:
        raise ReportError(f"{out} holds no finished runs (no */summary.json): run the sweep first")
    for row in rows:
        missing = [c for c in REQUIRED if c not in row]
        if missing:
            raise ReportError(f"the summary of {row.get('agent', '?')} in {out} lacks {', '.join(missing)}")
    folder.write_table(rows)
    folder.write_seed_table(list(grid.get("jobs", {})))
    rows = read_table(folder.table)  # the table's text form, as every reader of results.csv sees it
    for row in rows:
        for column in REQUIRED[3:]:
            try:
                float(row[column])
            except (TypeError, ValueError):
                raise ReportError(
                    f"{row['agent']} on {row['map']}: {column} = {row[column]!r} is not a number"
                ) from None
    return rows


def _signed(x: float) -> str:
    """A bias to 3 places with its sign; a zero one without."""
    return f"{x:+.3f}" if round(x, 3) else "0.000"


def selection_bias_lines(out: Path, rows: list[dict]) -> list[str]:
    """A table of the records that ``python -m experiments.selection_bias RUN --json
    out/selection-bias/RUN.json`` wrote (the thesis's best-of-DSMC-estimates protocol against
    the exact best), in the results table's order; none where the folder has no records."""
    records = {}
    for path in sorted((out / "selection-bias").glob("*.json")):
        try:
            record = json.loads(path.read_text())
            records[record["run"]] = record
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ReportError(f"{path} is not a selection_bias record: {err}") from None
    if not records:
        return []
    lines = [
        "## The thesis's protocol against exact values",
        "",
        "The best of DSMC estimates (eps_err = kappa = 0.05) over every snapshot and seed, against "
        "the exact best (`python -m experiments.selection_bias`); from kept results the spread is "
        "an upper bound.",
        "",
        "| agent | map | from | snapshots x seeds | exact best | the protocol once (the exact value it picks) "
        "| resampled: mean (5th-95th) | exact value picked, mean | bias |",
        "|" + "---|" * 9,
    ]
    for row in rows:
        record = records.get(run_slug(row["agent"], row["map"], float(row["noise"])))
        if record is None:
            continue
        drawn, again = record.get("drawn"), record["resampled"]
        once = f"{drawn['protocol']:.3f} ({drawn['picked_exact']:.3f})" if drawn else "-"
        lines.append(
            f"| {row['agent']} | {row['map']} | {record['source']} | {record['snapshots']} x "
            f"{len(record['seeds'])} | {record['exact_best']:.3f} | {once} | {again['protocol_mean']:.3f} "
            f"({again['protocol_p5']:.3f}-{again['protocol_p95']:.3f}) | {again['picked_exact_mean']:.3f} "
            f"| {_signed(again['bias_mean'])} |"
        )
    return lines + [""]


def reading_order(rows: list[dict]) -> list[dict]:
    """The rows per section (a map at a noise, in the order they first appear), the
    baselines (method ``none``) first, then the agent types by name: a folder that gathered
    runs of several sweeps (``experiments.sweep.collect``) lists them in the order they came."""
    sections = _sections(rows)
    return sorted(rows, key=lambda r: (sections.index(section_of(r)), r["method"] != "none", r["agent"]))


TABLE = (
    "agent", "map", "noise", "initial_grp", "initial_grp_of_optimal", "initial_return", "initial_var",
    "global_grp", "global_return", "best_seed", "best_episode", "diverged_seeds",
)  # fmt: skip
TEXT_COLUMNS = ("agent", "map", "noise", "best_seed", "best_episode", "diverged_seeds")


def table_lines(rows: list[dict]) -> list[str]:
    """The results table in Markdown, numbers to 3 places."""
    lines = ["| " + " | ".join(TABLE) + " |", "|" + "---|" * len(TABLE)]
    for r in rows:
        cells = [r.get(c, "") if c in TEXT_COLUMNS else f"{float(r.get(c) or 'nan'):.3f}" for c in TABLE]
        lines.append("| " + " | ".join(cells) + " |")
    if any(r.get("tied_snapshots", "1") not in ("", "1") for r in rows):
        lines += [
            "",
            "Where several snapshots tie in the primary metric (all at initial GRP 0, say), the one "
            "with the best global GRP is described.",
        ]
    return lines


def build_report(out: Path) -> Path:
    """Draw every figure of the results folder ``out`` and write ``out/report.md``."""
    out = Path(out)
    folder = out / "figures"
    for path, kind in ((folder, "a folder"), (out / "report.md", "a file")):
        if path.exists() and path.is_dir() != (kind == "a folder"):
            raise ReportError(f"{path} is in the way: the report writes it as {kind}; move it")
    rows = reading_order(read_rows(out))
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# DSMC ESR sweep report", "", f"Results: `{out / 'results.csv'}` ({len(rows)} runs).", ""]
    lines += table_lines(rows)
    lines += ["", "## Initial GRP of the best agents", ""]
    if _several_limits(rows):
        best = _bars(out, best_limit_rows(rows), "initial_grp", "initial GRP, best limit per strategy", folder,
                     "initial_grp_best_limit")  # fmt: skip
        lines += ["Per strategy, the distance limit with the best initial GRP (thesis Figures 6.x):", "",
                  f"![best limits]({best})", "", "Every agent type:", ""]  # fmt: skip
    for column, title in (
        ("initial_grp", "initial GRP (best snapshot)"),
        ("initial_return", "initial return (the best snapshot's)"),
        ("initial_var", "initial return variance (the best snapshot's)"),
    ):
        lines += [f"![{title}]({_bars(out, rows, column, title, folder, column)})", ""]
    lines += seed_lines(out, rows)
    lines += selection_bias_lines(out, rows)
    lines += ["## Learning curves", ""]
    for key in _sections(rows):
        if (path := _curves(out, rows, key, folder)) is not None:
            lines += [f"![curves {_section_name(key)}]({path})", ""]
    lines += ["## Heatmaps of the best agents", ""]
    for r in rows:
        heat = [f"![]({p})" for p in _heatmaps(out, r, folder)]
        lines += [f"### {r['agent']} on {_section_name(section_of(r))}", "", *heat, ""]
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, prog="python -m experiments.report", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "out",
        type=Path,
        metavar="DIR",
        help="a sweep's results folder (its run folders' summaries; results.csv is written anew from them)",
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    print(build_report(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
