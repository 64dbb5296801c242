"""Summary statistics the package reports itself (``dpdjax.evaluate``'s JSON); the experiments'
tests and intervals (``experiments/stats.py``) build on them."""

from __future__ import annotations

import numpy as np


def standard_error(x) -> float:
    """Standard error of the mean of ``x`` over all its entries: the standard deviation
    (ddof=1) over sqrt(n); 0 for one value."""
    x = np.asarray(x, np.float64).ravel()
    return float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0
