"""Racetrack in JAX: tracks, the pure environment, and drawing."""

from racetrack_jax.env import (
    ACCELERATIONS,
    BEYOND_BOUND,
    CRASHED,
    GOAL_REACHED,
    N_ACTIONS,
    OBS_SIZE,
    OUTCOME_NAMES,
    RUNNING,
    STEP_CAP,
    EnvParams,
    EnvState,
    Racetrack,
)
from racetrack_jax.track import Track, TrackError, load_track, shipped_maps

__all__ = [
    "ACCELERATIONS",
    "BEYOND_BOUND",
    "CRASHED",
    "GOAL_REACHED",
    "N_ACTIONS",
    "OBS_SIZE",
    "OUTCOME_NAMES",
    "RUNNING",
    "STEP_CAP",
    "EnvParams",
    "EnvState",
    "Racetrack",
    "Track",
    "TrackError",
    "load_track",
    "shipped_maps",
]
