"""Small statistics for reporting runs: binomial intervals and bootstrap bands (numpy only)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z).

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes.
    ``trials == 0`` gives the uninformative (0, 1).
    """
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def bootstrap_mean_ci(samples: np.ndarray, level: float = 0.95, resamples: int = 2000,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 (seeds) with a percentile-bootstrap band, for every other index.

    ``samples`` is (n_seeds, ...) with nan where a seed has no value; returns (mean, low, high), each of
    shape samples.shape[1:]. With one seed the band is the value itself (nothing to resample).
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
        squeeze = True
    else:
        squeeze = False
    n = x.shape[0]
    mean = np.nanmean(x, axis=0) if n else np.full(x.shape[1:], np.nan)
    if n <= 1:
        low = high = mean
    else:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, n, size=(resamples, n))
        boots = np.nanmean(x[idx], axis=1)  # (resamples, ...)
        alpha = (1.0 - level) / 2
        low = np.nanquantile(boots, alpha, axis=0)
        high = np.nanquantile(boots, 1.0 - alpha, axis=0)
    if squeeze:
        return mean[0], low[0], high[0]
    return mean, low, high


def nan_to_none(x: Any) -> Any:
    """NaN -> None throughout dicts and lists, so that the output is strict JSON."""
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [nan_to_none(v) for v in x]
    return x
