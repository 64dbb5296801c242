"""The summary statistics the experiments report."""

from __future__ import annotations

import numpy as np

FINAL_FRACTION = 0.1  # "final" values: the mean over the last 10% of updates


def final_mean(x, fraction: float = FINAL_FRACTION) -> float:
    """Mean over the last ``fraction`` of a per-update series (at least one update)."""
    n = max(1, int(round(len(x) * fraction)))
    return float(np.mean(np.asarray(x)[-n:]))


def mean_std(x, ddof: int = 0) -> dict:
    """mean, std (with ``ddof``; 0 where there are no more than ddof values), n, min and max of
    the values of ``x`` (any shape)."""
    x = np.asarray(x, np.float64).ravel()
    return dict(mean=float(x.mean()), std=float(x.std(ddof=ddof)) if x.size > ddof else 0.0, n=int(x.size),
                min=float(x.min()), max=float(x.max()))
