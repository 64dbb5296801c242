"""The summary statistics the experiments report."""

from __future__ import annotations

import numpy as np
from scipy import stats as scipy_stats

from dpdjax.stats import standard_error  # one definition: dpdjax.evaluate's JSON reports it too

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


def mean_se(x) -> dict:
    """mean, standard error (:func:`standard_error`), std (ddof=1) and n of the values of ``x``."""
    x = np.asarray(x, np.float64).ravel()
    return dict(mean=float(x.mean()), se=standard_error(x), std=float(x.std(ddof=1)) if x.size > 1 else 0.0,
                n=int(x.size))


def welch(a, b, *, alpha: float = 0.05) -> dict:
    """Welch's two-sample t-test of mean(a) - mean(b) (unequal variances, two-sided).

    a, b: the per-unit values (one per seed, or per map) of two variants, any shape (raveled).
    Returns difference, standard_error = sqrt(s_a^2/n_a + s_b^2/n_b) (ddof=1), t, df
    (Welch-Satterthwaite), p (two-sided), n_a, n_b, significant (p < alpha) and alpha.
    t, df and p are None where the standard error is 0 (fewer than two values on both sides,
    or no spread at all).
    """
    a, b = (np.asarray(v, np.float64).ravel() for v in (a, b))
    d = float(a.mean() - b.mean())
    va = a.var(ddof=1) / a.size if a.size > 1 else 0.0
    vb = b.var(ddof=1) / b.size if b.size > 1 else 0.0
    se = float(np.sqrt(va + vb))
    out = dict(difference=d, standard_error=se, t=None, df=None, p=None, n_a=int(a.size), n_b=int(b.size),
               significant=False, alpha=alpha)
    if se > 0:
        df = (va + vb) ** 2 / ((va ** 2 / (a.size - 1) if a.size > 1 else 0.0)
                               + (vb ** 2 / (b.size - 1) if b.size > 1 else 0.0))
        t = d / se
        p = float(2.0 * scipy_stats.t.sf(abs(t), df))
        out.update(t=float(t), df=float(df), p=p, significant=bool(p < alpha))
    return out


def paired(a, b) -> dict:
    """Mean of the paired differences a_i - b_i (the same map or start on both sides), with its
    standard error over pairs, t, df = n - 1 and the two-sided p."""
    a, b = (np.asarray(v, np.float64).ravel() for v in (a, b))
    if a.shape != b.shape:
        raise ValueError(f"paired: a and b must have the same size, got {a.size} and {b.size}")
    d = a - b
    se = standard_error(d)
    out = dict(difference=float(d.mean()), standard_error=se, t=None, df=int(d.size - 1), p=None, n=int(d.size))
    if se > 0:
        t = float(d.mean() / se)
        out.update(t=t, p=float(2.0 * scipy_stats.t.sf(abs(t), d.size - 1)))
    return out
