"""Figures (PNG and PDF) and a Markdown report of a sweep's results folder.

    python -m experiments.report runs/

Figures: best initial GRP per agent type against the baselines per map (thesis Figures
6.1, 6.2); initial return and variance (6.12-6.15); global GRP / return, considered-states
and pseudo heatmaps of the best agents (6.3-6.11); learning curves (returns, E(J_O), psi,
share of pseudo starts).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.sweep.folder import RunFolder, atomic_write_bytes, read_table, run_slug  # noqa: E402
from experiments.verdicts import seed_lines  # noqa: E402
from racetrack_jax import load_track  # noqa: E402
from racetrack_jax.render import draw_heatmap  # noqa: E402


def _save(fig, folder: Path, name: str) -> str:
    for suffix in (".png", ".pdf"):
        tmp = folder / f".{name}.tmp{suffix}"
        fig.savefig(tmp, dpi=130, bbox_inches="tight")
        tmp.replace(folder / f"{name}{suffix}")
    plt.close(fig)
    return f"figures/{name}.png"


def _run_folder(out: Path, row: dict) -> RunFolder:
    return RunFolder(out, run_slug(row["agent"], row["map"], float(row["noise"])))


def _seed_bests(out: Path, row: dict, column: str) -> list[float]:
    """Each seed's best snapshot by the run's primary metric, where ``column`` is it (the
    summary's ``best_by_seed``); [] otherwise."""
    primary = "initial_grp" if row.get("prop", "grp") == "grp" else "initial_return"
    summary = _run_folder(out, row).summary() if column == primary else None
    return [float(v) for v in (summary or {}).get("best_by_seed", {}).values()]


def _bars(out, rows, maps, column, title, folder, name):
    """One bar per agent type (its best snapshot, the value printed on it), each seed's
    best as a dot on it: the seeds are visible, not one bar alone."""
    tallest = max(sum(r["map"] == m for r in rows) for m in maps)
    fig, axes = plt.subplots(1, len(maps), figsize=(5.5 * len(maps), 1.6 + 0.32 * tallest), squeeze=False)
    for ax, map_name in zip(axes[0], maps, strict=True):
        sub = [r for r in rows if r["map"] == map_name]
        values = [float(r[column]) for r in sub]
        colours = ["#7f8c8d" if r["method"] == "none" else "#2980b9" for r in sub]
        y = np.arange(len(sub))
        ax.barh(y, values, color=colours, alpha=0.8)
        for i, (row, value) in enumerate(zip(sub, values, strict=True)):
            seeds = _seed_bests(out, row, column)
            ax.plot(seeds, [i] * len(seeds), "o", color="black", markersize=3.5, zorder=3)
            ax.annotate(f"{value:.3f}", (value, i), xytext=(3, 0), textcoords="offset points",
                        va="center", fontsize="x-small")  # fmt: skip
        ax.set_yticks(y, [r["agent"] for r in sub], fontsize="small")
        if column.endswith("grp"):  # a probability: the whole [0, 1] scale, so that 1e-7 looks like 0
            ax.set_xlim(0, 1.12)
        ax.set_title(map_name)
        ax.set_xlabel(column.replace("_", " ") + " (bar: best seed; dots: each seed's best)")
        ax.invert_yaxis()
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, folder, name)


def best_limit_rows(rows: list[dict]) -> list[dict]:
    """Thesis Figures 6.x: per map and method (EIDP / EPRP, G / R, learner), one row per
    strategy, the distance limit of the best initial GRP (initial return for R; Appendix
    A.2's selection of the best-performing configuration); baselines (method none) and
    methods without pseudo states kept as they are."""
    metric = lambda r: float(r["initial_grp"] if r.get("prop", "grp") == "grp" else r["initial_return"])
    best: dict[tuple, dict] = {}
    for r in rows:
        if not r.get("strategy"):
            best[(r["map"], r["agent"])] = r
            continue
        key = (r["map"], r["learner"], r["method"], r["prop"], r["strategy"])
        if key not in best or metric(r) > metric(best[key]):
            best[key] = r
    picked = list(best.values())
    return [
        {**r, "agent": f"{r['method'].upper()}-{r['prop'][0].upper()} {r['strategy']} ({r['limit']})"}
        if r.get("strategy")
        else r
        for r in picked
    ]


def _curves(out: Path, rows, map_name, folder):
    fig, grid = plt.subplots(3, 2, figsize=(13, 12))
    axes = grid.ravel()  # a grid readable at page width
    for row in rows:
        if row["map"] != map_name:
            continue
        c = _run_folder(out, row).read_curves()
        if c is not None:
            episode = c["episode"]
            axes[0].plot(episode, c["mean_return"].mean(-1), label=row["agent"])
            if "e_orig" in c:
                n = len(c["e_orig"])
                axes[1].plot(episode[-n:], c["e_orig"].mean(-1), label=f"{row['agent']} E(J_O)")
                axes[1].plot(episode[-n:], c["psi"].mean(-1), "--", label=f"{row['agent']} psi")
            axes[2].plot(episode, c["pseudo_share"].mean(-1), label=row["agent"])
            if "frontier_pseudo" in c:  # [stages, S, 3]: min, 10th percentile, median
                line = axes[3].plot(
                    c["frontier_episode"],
                    np.nanmin(c["frontier_pseudo"][..., 0], -1),
                    label=f"{row['agent']} min",
                )
                axes[3].plot(
                    c["frontier_episode"],
                    np.nanmedian(c["frontier_pseudo"][..., 2], -1),
                    ":",
                    color=line[0].get_color(),
                    label=f"{row['agent']} median",
                )
            if "snapshot_initial_grp" in c:
                grp = c["snapshot_initial_grp"]
                line = axes[5].plot(c["snapshot_episode"], np.nanmean(grp, -1), label=f"{row['agent']} mean")
                axes[5].plot(
                    c["snapshot_episode"],
                    np.nanmax(grp, -1),
                    ":",
                    color=line[0].get_color(),
                    label=f"{row['agent']} best seed",
                )
            if "loss" in c:
                line = axes[4].semilogy(c["call_episode"], c["loss"].mean(-1), label=f"{row['agent']} loss")
                axes[4].semilogy(
                    c["call_episode"],
                    c["q_abs_max"].max(-1),
                    "--",
                    color=line[0].get_color(),
                    label=f"{row['agent']} max |Q|",
                )
    titles = (
        "mean discounted return per block",
        "evaluations and psi",
        "share of pseudo starts",
        "pseudo states' goal distance",
        "mean loss and max |Q| per call",
        "exact initial GRP of the snapshots",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("episode")
    axes[3].set_ylabel("path distance to the goal (cells)")
    for ax in axes[:2].tolist() + axes[3:].tolist():
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="x-small")
    fig.tight_layout()
    return _save(fig, folder, f"curves_{map_name}")


def _heatmaps(out: Path, row, folder: Path) -> list[str]:
    track = load_track(row["map"])
    maps = _run_folder(out, row).read_best()
    if maps is None:
        raise ReportError(
            f"{_run_folder(out, row).path} has no best.npz: its final evaluation did not finish"
        )
    names = []
    base = f"{row['agent']}_{Path(row['map']).stem}".replace(" ", "_").replace("=", "")
    for key, title, label in (
        ("global_grp", "global GRP", "GRP"),
        ("global_return", "global return", "return"),
        ("considered", "considered states", "count"),
        ("pseudo_count", "pseudo initial states", "count"),
    ):
        values = maps[key]
        if key == "pseudo_count" and not np.nansum(values):
            continue
        fig, ax = plt.subplots(figsize=(max(4, track.shape[1] / 4), max(3, track.shape[0] / 4)))
        vmin, vmax = (0, 1) if key == "global_grp" else (None, None)
        draw_heatmap(
            track, values, ax=ax, title=f"{row['agent']}: {title}", label=label, vmin=vmin, vmax=vmax
        )
        names.append(_save(fig, folder, f"heat_{key}_{base}"))
    return names


class ReportError(ValueError):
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


def read_rows(table: Path) -> list[dict]:
    """The results table, checked: a header with the columns the report draws, numbers
    where numbers belong, and at least one row."""
    if not table.exists():
        raise ReportError(f"{table} does not exist: run the sweep first")
    try:
        rows = read_table(table)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ReportError(f"{table} cannot be read: {err}") from None
    if not rows:
        raise ReportError(f"{table} holds no runs")
    missing = [c for c in REQUIRED if c not in rows[0]]
    if missing:
        raise ReportError(
            f"{table} lacks the columns {', '.join(missing)} (edited by hand?); rerun the sweep to rewrite it"
        )
    for n, row in enumerate(rows, start=2):
        for column in REQUIRED[3:]:
            try:
                float(row[column])
            except (TypeError, ValueError):
                raise ReportError(f"{table}:{n}: {column} = {row[column]!r} is not a number") from None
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
    """The rows per map (maps in the order they first appear), the baselines (method
    ``none``) first, then the agent types by name: a folder that gathered runs of several
    sweeps (``experiments.sweep.collect``) lists them in the order they came."""
    maps = list(dict.fromkeys(r["map"] for r in rows))
    return sorted(rows, key=lambda r: (maps.index(r["map"]), r["method"] != "none", r["agent"]))


def build_report(out: Path) -> Path:
    """Draw every figure of the results folder ``out`` and write ``out/report.md``."""
    out = Path(out)
    table = out / "results.csv"
    rows = reading_order(read_rows(table))
    folder = out / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    maps = list(dict.fromkeys(r["map"] for r in rows))
    lines = ["# DSMC ESR sweep report", "", f"Results: `{table}` ({len(rows)} runs).", ""]
    columns = [
        "agent",
        "map",
        "initial_grp",
        "initial_grp_of_optimal",
        "initial_return",
        "initial_var",
        "global_grp",
        "global_return",
        "best_seed",
        "best_episode",
        "diverged_seeds",
    ]
    lines += ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = [
            r.get(c, "")
            if c in ("agent", "map", "best_seed", "best_episode", "diverged_seeds")
            else f"{float(r.get(c, 'nan')):.3f}"
            for c in columns
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if any(r.get("tied_snapshots", "1") not in ("", "1") for r in rows):
        lines += [
            "",
            "Where several snapshots tie in the primary metric (all at initial GRP 0, say), the one "
            "with the best global GRP is described.",
        ]
    best_rows = best_limit_rows(rows)
    lines += [
        "",
        "## Initial GRP of the best agents",
        "",
        "Per strategy, the distance limit with the best initial GRP (thesis Figures 6.x):",
        "",
        f"![best limits]({_bars(out, best_rows, maps, 'initial_grp', 'initial GRP, best limit per strategy', folder, 'initial_grp_best_limit')})",
        "",
        "Every agent type:",
        "",
        f"![initial GRP]({_bars(out, rows, maps, 'initial_grp', 'initial GRP (best snapshot)', folder, 'initial_grp')})",
        "",
    ]
    lines += [
        f"![initial return]({_bars(out, rows, maps, 'initial_return', 'initial return', folder, 'initial_return')})",
        "",
    ]
    lines += [
        f"![initial variance]({_bars(out, rows, maps, 'initial_var', 'initial return variance', folder, 'initial_var')})",
        "",
    ]
    lines += seed_lines(out, rows)
    lines += selection_bias_lines(out, rows)
    lines += ["## Learning curves", ""]
    for map_name in maps:
        lines += [f"![curves {map_name}]({_curves(out, rows, map_name, folder)})", ""]
    lines += ["## Heatmaps of the best agents", ""]
    for r in rows:
        lines += (
            [f"### {r['agent']} on {r['map']}", ""] + [f"![]({p})" for p in _heatmaps(out, r, folder)] + [""]
        )
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.report", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("out", type=Path, metavar="DIR", help="a sweep's results folder (with results.csv)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        print(build_report(args.out))
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
