"""The report's figures as functions of their data (no run folder is read here): bars of
the best snapshots with each seed's best, learning curves with the spread over seeds, and
per-cell heatmaps. ``experiments.report`` gathers the data and names the files.

Each returns a Matplotlib figure; ``save`` writes it as PNG and PDF.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.sweep.errors import SweepError  # noqa: E402
from racetrack_jax import Track  # noqa: E402
from racetrack_jax.render import draw_heatmap, save_figure  # noqa: E402

BASELINE_COLOUR, METHOD_COLOUR = "#7f8c8d", "#2980b9"
SMOOTHING = 5  # points of the centred moving mean the curves draw (a block or call each)


@dataclass(frozen=True)
class Bar:
    """One agent type's bar: its best snapshot's value, each seed's best where the run
    records them (empty otherwise), whether it is a baseline."""

    label: str
    value: float
    seeds: tuple[float, ...] = ()
    baseline: bool = False


@dataclass(frozen=True)
class Series:
    """One run's curve: x [T] and y [T, S] (one column per seed, NaN where a seed has no
    value), drawn as the mean over seeds with the seeds' range shaded."""

    label: str
    x: np.ndarray
    y: np.ndarray
    dashed: bool = False


@dataclass
class Panel:
    """One axes of a curves figure."""

    title: str
    series: list[Series] = field(default_factory=list)
    ylabel: str = ""
    log: bool = False


def save(fig, folder: Path, name: str) -> str:
    """``fig`` as ``folder/name.png`` and ``.pdf`` (each written whole, then renamed); the
    PNG's path relative to the report."""
    for suffix in (".png", ".pdf"):
        try:
            save_figure(fig, folder / f"{name}{suffix}", dpi=130, close=suffix == ".pdf")
        except OSError as err:
            raise SweepError(f"cannot write {folder / (name + suffix)}: {err.strerror or err}") from None
    return f"{folder.name}/{name}.png"


def bars(sections: list[tuple[str, list[Bar]]], xlabel: str, title: str, probability: bool):
    """One panel per section (a map at a noise), one bar per agent type with its value
    printed beside it and each seed's best as a dot where known. A probability gets the
    whole [0, 1] scale, so that 1e-7 does not look like a bar."""
    tallest = max(len(b) for _, b in sections)
    fig, axes = plt.subplots(
        1, len(sections), figsize=(5.5 * len(sections), 1.6 + 0.32 * tallest), squeeze=False
    )
    for ax, (name, row) in zip(axes[0], sections, strict=True):
        y = np.arange(len(row))
        values = np.array([b.value for b in row])
        ax.barh(y, values, color=[BASELINE_COLOUR if b.baseline else METHOD_COLOUR for b in row], alpha=0.8)
        for i, b in enumerate(row):
            ax.plot(b.seeds, [i] * len(b.seeds), "o", color="black", markersize=3.5, zorder=3)
            ax.annotate(f"{b.value:.3f}", (b.value, i), xytext=(3, 0), textcoords="offset points",
                        va="center", fontsize="x-small")  # fmt: skip
        finite = values[np.isfinite(values)]
        top = max(float(finite.max()) if finite.size else 1.0, max(max(b.seeds, default=0) for b in row))
        ax.set_xlim(0, 1.15 if probability else max(top, 1e-12) * 1.25)  # room for the labels
        ax.set_yticks(y, [b.label for b in row], fontsize="small")
        ax.set_title(name)
        dots = any(b.seeds for b in row)
        ax.set_xlabel(xlabel + (" (bar: best seed; dots: each seed's best)" if dots else ""))
        ax.invert_yaxis()
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def smooth(y: np.ndarray, points: int = SMOOTHING) -> np.ndarray:
    """A centred moving mean over ``points`` rows of y [T, ...], NaN-aware, same shape; the
    ends average what they have."""
    y = np.asarray(y, dtype=float)
    if len(y) < 2 or points < 2:
        return y
    kernel = np.ones(points)
    valid = np.isfinite(y)
    filled = np.where(valid, y, 0.0)
    n, half = len(y), points // 2  # "full" then the centred slice: length n for any n (not "same")
    conv = lambda a: np.apply_along_axis(lambda c: np.convolve(c, kernel)[half : half + n], 0, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        return conv(filled) / conv(valid.astype(float))


def curves(panels: list[Panel], title: str, columns: int = 2):
    """A grid of panels, each series its mean over seeds (smoothed) and the seeds' range
    (min to max, smoothed) shaded. One colour per run throughout (20 distinguishable, the
    first 10 in distinct hues), one legend for the figure below the grid, out of the curves' way."""
    labels = list(dict.fromkeys(s.label.split(" | ")[0] for p in panels for s in p.series))
    # tab20's ten hues first, then their light twins: the first ten runs never share a hue
    hues = [plt.get_cmap("tab20")(i) for i in (*range(0, 20, 2), *range(1, 20, 2))]
    colour = {label: hues[i % len(hues)] for i, label in enumerate(labels)}
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(7 * columns, 3.6 * rows), squeeze=False)
    for ax, panel in zip(axes.ravel(), panels, strict=False):
        for s in panel.series:
            run = s.label.split(" | ")[0]
            y = np.asarray(s.y, dtype=float).reshape(len(s.x), -1)
            with warnings.catch_warnings():  # a block where no seed has a value stays NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = smooth(np.nanmean(y, 1))
                low, high = smooth(np.nanmin(y, 1)), smooth(np.nanmax(y, 1))
            ax.plot(s.x, mean, "--" if s.dashed else "-", color=colour[run], lw=1.2)
            if y.shape[1] > 1 and not s.dashed:
                ax.fill_between(s.x, low, high, color=colour[run], alpha=0.12, lw=0)
        if panel.log:
            ax.set_yscale("log")
        ax.set_title(panel.title)
        ax.set_xlabel("episode")
        ax.set_ylabel(panel.ylabel)
    for ax in axes.ravel()[len(panels) :]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colour[label], lw=2) for label in labels]
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.04 + 0.012 * len(labels) / 3, 1, 0.98))
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize="small", frameon=False)
    return fig


@dataclass(frozen=True)
class SeedCurves:
    """One run's per-seed curve: x [T] and y [T, S], every seed drawn as its own line,
    labelled by ``seeds`` (the run's seed numbers)."""

    label: str
    x: np.ndarray
    y: np.ndarray
    seeds: tuple[int, ...]


def every_seed(
    runs: list[SeedCurves], title: str, ylabel: str, levels: tuple[float, ...] = (), columns: int = 3
):
    """One panel per run, each seed a line of its own (a seed number one colour in every
    panel) on shared axes, and dotted horizontal lines at ``levels``: a figure that
    hides no seed behind a mean."""
    rows = -(-len(runs) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, 3.1 * rows), squeeze=False, sharey=True)
    for ax, run in zip(axes.ravel(), runs, strict=False):
        y = np.asarray(run.y, dtype=float).reshape(len(run.x), -1)
        for column, seed in enumerate(run.seeds):
            ax.plot(run.x, y[:, column], lw=1.0, color=plt.get_cmap("tab10")(seed % 10), label=f"seed {seed}")
        for level in levels:
            ax.axhline(level, color="black", lw=0.7, ls=":")
        ax.set_title(run.label, fontsize="medium")
        ax.set_xlabel("episode")
    for ax in axes[:, 0]:
        ax.set_ylabel(ylabel)
    for ax in axes.ravel()[len(runs) :]:
        ax.axis("off")
    for ax in axes.ravel()[: len(runs)]:  # runs may hold other seeds
        ax.legend(fontsize="x-small", frameon=False, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def heatmap(track: Track, values: np.ndarray, title: str, label: str, log: bool = False, unit_range=False):
    """Per-cell values over the track (``racetrack_jax.render.draw_heatmap``); counts that
    span orders of magnitude on a log scale, so that the start cells do not make the rest
    of the track one colour; a probability on [0, 1]."""
    fig, ax = plt.subplots(figsize=(max(4, track.shape[1] / 4), max(3, track.shape[0] / 4)))
    vmin, vmax = (0, 1) if unit_range else (None, None)
    draw_heatmap(track, values, ax=ax, title=title, label=label, vmin=vmin, vmax=vmax, log=log)
    return fig
