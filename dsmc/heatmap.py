"""Per-cell heatmaps of DSMC results: global GRP / return (thesis Figure 4.2), and the
considered-states and pseudo-state counts of later chapters."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from racetrack_jax import Track
from racetrack_jax.render import draw_heatmap, save_figure


def cell_map(track: Track, pos, values, reduce: str = "mean") -> np.ndarray:
    """float[H, W]: ``values`` of states at ``pos`` (int[N, 2]) gathered per cell
    (``mean``, ``max`` or ``sum`` of the states on a cell); NaN on cells without one."""
    pos, values = np.asarray(pos).reshape(-1, 2), np.asarray(values, dtype=float).reshape(-1)
    if len(pos) != len(values):
        raise ValueError(f"{len(pos)} positions but {len(values)} values")
    height, width = track.shape
    flat = pos[:, 0] * width + pos[:, 1]
    count = np.bincount(flat, minlength=height * width)
    if reduce == "mean":
        out = np.bincount(flat, weights=values, minlength=height * width) / np.maximum(count, 1)
    elif reduce == "sum":
        out = np.bincount(flat, weights=values, minlength=height * width)
    elif reduce == "max":
        out = np.full(height * width, -np.inf)
        np.maximum.at(out, flat, values)
    else:
        raise ValueError(f"reduce must be mean, sum or max, got {reduce!r}")
    return np.where(count > 0, out, np.nan).reshape(height, width)


def save_heatmap(
    track: Track, cell_values: np.ndarray, path: str | Path, title: str, label: str, **kwargs
) -> Path:
    """Draw ``cell_values`` (float[H, W]) over the track and save it (PNG or PDF by suffix)."""
    return save_figure(draw_heatmap(track, cell_values, title=title, label=label, **kwargs), path)
