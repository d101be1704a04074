"""Matplotlib pictures of a track: runs on it (thesis Figure 2.4) and per-cell heatmaps."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless by default; importing pyplot later keeps this backend
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from racetrack_jax.track import FREE, GOAL, START, WALL, Track  # noqa: E402

_CELL_COLOURS = {FREE: "#ffffff", START: "#9b59b6", GOAL: "#2ecc71", WALL: "#2c3e50"}


def _track_image(track: Track) -> np.ndarray:
    cmap = [matplotlib.colors.to_rgb(_CELL_COLOURS[code]) for code in (FREE, START, GOAL, WALL)]
    return np.asarray(cmap)[track.grid]


def _axes(track: Track, ax):
    if ax is None:
        height, width = track.shape
        _, ax = plt.subplots(figsize=(max(4.0, width / 4), max(3.0, height / 4)))
    ax.set_xticks([])
    ax.set_yticks([])
    return ax


def draw_track(track: Track, ax=None):
    """Walls dark, start cells purple, goal cells green; rows downwards as in the file."""
    ax = _axes(track, ax)
    ax.imshow(_track_image(track), interpolation="nearest")
    return ax


def draw_trajectories(track: Track, trajectories: Sequence[np.ndarray], ax=None, labels=None):
    """Draw the track and each trajectory (int[T, 2] (row, col) positions) as a line of moves."""
    ax = draw_track(track, ax)
    for k, traj in enumerate(trajectories):
        traj = np.asarray(traj)
        label = None if labels is None else labels[k]
        ax.plot(traj[:, 1], traj[:, 0], "-o", ms=3, lw=1.2, label=label)
    if labels is not None:
        ax.legend(loc="best", fontsize="small")
    return ax


def draw_heatmap(
    track: Track,
    values: np.ndarray,
    ax=None,
    title=None,
    cmap="viridis",
    vmin=None,
    vmax=None,
    label=None,
    log=False,
):
    """Per-cell ``values`` (float[H, W], NaN where undefined) over the track, with walls,
    start and goal cells drawn and a colour bar; with ``log`` a logarithmic colour scale
    over the positive values (zeros and below drawn as undefined)."""
    ax = _axes(track, ax)
    values = np.asarray(values, dtype=float)
    if values.shape != track.shape:
        raise ValueError(f"values have shape {values.shape}, track is {track.shape}")
    # walls dark; goal cells light grey crossed in black and start cells ringed in red, so
    # that neither reads as a value of the colour scale
    background = np.where(
        (track.grid == WALL)[..., None], matplotlib.colors.to_rgb(_CELL_COLOURS[WALL]), 0.85
    )
    ax.imshow(background, interpolation="nearest")
    drivable = (track.grid == FREE) | (track.grid == START)
    shown = np.where(drivable, values, np.nan)
    norm = None
    if log:
        shown = np.where(shown > 0, shown, np.nan)
        positive = shown[np.isfinite(shown)]
        if positive.size:
            low, high = float(positive.min()), float(positive.max())
            norm = matplotlib.colors.LogNorm(vmin=low, vmax=max(high, low * 10))
        vmin = vmax = None
    image = ax.imshow(shown, interpolation="nearest", cmap=cmap, vmin=vmin, vmax=vmax, norm=norm)
    size = max(4.0, 400.0 / max(track.shape))
    rows, cols = np.nonzero(track.grid == GOAL)
    ax.scatter(cols, rows, marker="x", s=size, c="black", linewidths=0.7, label="goal")
    rows, cols = np.nonzero(track.grid == START)
    ax.scatter(
        cols, rows, marker="s", s=size, facecolors="none", edgecolors="red", linewidths=0.8, label="start"
    )
    ax.legend(loc="upper right", fontsize="x-small", framealpha=0.8)
    ax.figure.colorbar(image, ax=ax, fraction=0.03, pad=0.02, label=label)
    if title:
        ax.set_title(title)
    return ax


def save_figure(ax, path: str | Path, dpi: int = 150, close: bool = True) -> Path:
    """Save the figure of ``ax`` (axes or a figure itself; PNG or PDF by suffix) atomically,
    and close it unless ``close`` is False (to save it again in another format)."""
    path, figure = Path(path), ax.figure  # a Figure's .figure is itself
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")  # two processes never share one
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(tmp, dpi=dpi, bbox_inches="tight")
        tmp.replace(path)
    except OSError:  # a full disk, say: no half-written temporary file stays behind
        tmp.unlink(missing_ok=True)
        raise
    finally:
        if close:
            plt.close(figure)
    return path
