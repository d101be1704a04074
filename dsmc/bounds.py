"""Sample sizes and confidence intervals for DSMC estimates (thesis section 4.2)."""

from __future__ import annotations

import math

import numpy as np


def _check(eps: float, kappa: float, value_range: float) -> None:
    if not eps > 0:
        raise ValueError(f"eps must be positive, got {eps}")
    if not 0 < kappa < 1:
        raise ValueError(f"kappa must lie in (0, 1), got {kappa}")
    if not value_range > 0:
        raise ValueError(f"value_range must be positive, got {value_range}")


def sample_size(eps: float, kappa: float, value_range: float = 1.0) -> int:
    """Runs n such that P(|estimate - truth| > eps) < kappa for a mean of values in a range
    of width ``value_range``: the Okamoto / Chernoff-Hoeffding bound
    n = ceil(value_range^2 * ln(2 / kappa) / (2 eps^2)). 738 for eps = kappa = 0.05."""
    _check(eps, kappa, value_range)
    return math.ceil(value_range**2 * math.log(2 / kappa) / (2 * eps**2))


def hoeffding_half_width(runs, kappa: float, value_range: float = 1.0):
    """The eps that ``runs`` samples guarantee with confidence 1 - kappa (inverse of sample_size)."""
    _check(1.0, kappa, value_range)
    runs = np.asarray(runs, dtype=float)
    if (runs < 1).any():
        raise ValueError("runs must be at least 1")
    return value_range * np.sqrt(np.log(2 / kappa) / (2 * runs))


def wilson_interval(successes, runs, kappa: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval (confidence 1 - kappa) for a probability from ``successes`` of ``runs``."""
    from statistics import NormalDist

    _check(1.0, kappa, 1.0)
    successes, runs = np.asarray(successes, dtype=float), np.asarray(runs, dtype=float)
    if (runs < 1).any() or (successes < 0).any() or (successes > runs).any():
        raise ValueError("need 0 <= successes <= runs and runs >= 1")
    z = NormalDist().inv_cdf(1 - kappa / 2)
    p = successes / runs
    denom = 1 + z**2 / runs
    centre = (p + z**2 / (2 * runs)) / denom
    half = z * np.sqrt(p * (1 - p) / runs + z**2 / (4 * runs**2)) / denom
    return np.clip(centre - half, 0, 1), np.clip(centre + half, 0, 1)
