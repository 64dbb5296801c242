"""The experiments' statistics against independent references: scipy's own Welch and paired
t-tests, and a hand-computed example."""

import numpy as np
import pytest
from scipy import stats as scipy_stats

from experiments.stats import mean_se, paired, standard_error, welch


def test_welch_matches_scipy_and_a_hand_computed_case():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0, 7.0])
    w = welch(a, b)
    # by hand: means 2 and 5.5; s_a^2 = 1, s_b^2 = 5/3; se^2 = 1/3 + 5/12 = 3/4
    assert w["difference"] == pytest.approx(-3.5) and w["standard_error"] == pytest.approx(np.sqrt(0.75))
    df = 0.75 ** 2 / ((1 / 3) ** 2 / 2 + (5 / 12) ** 2 / 3)
    assert w["df"] == pytest.approx(df) and w["t"] == pytest.approx(-3.5 / np.sqrt(0.75))
    rng = np.random.default_rng(0)
    for n_a, n_b in ((5, 5), (3, 8), (12, 4)):
        x, y = rng.normal(0.0, 1.0, n_a), rng.normal(0.7, 2.0, n_b)
        ref = scipy_stats.ttest_ind(x, y, equal_var=False)
        w = welch(x, y)
        assert w["t"] == pytest.approx(ref.statistic, rel=1e-10)
        assert w["p"] == pytest.approx(ref.pvalue, rel=1e-8)
        assert w["df"] == pytest.approx(ref.df, rel=1e-10)
        assert w["significant"] == (ref.pvalue < 0.05) and (w["n_a"], w["n_b"]) == (n_a, n_b)


def test_paired_matches_scipy_and_refuses_unequal_sizes():
    rng = np.random.default_rng(1)
    x = rng.normal(size=16)
    y = x + rng.normal(0.3, 0.5, 16)
    ref = scipy_stats.ttest_rel(x, y)
    p = paired(x, y)
    assert p["t"] == pytest.approx(ref.statistic, rel=1e-10) and p["p"] == pytest.approx(ref.pvalue, rel=1e-8)
    assert p["df"] == 15 and p["standard_error"] == pytest.approx(np.std(x - y, ddof=1) / 4)
    with pytest.raises(ValueError, match="same size"):
        paired(x, y[:-1])


def test_no_spread_gives_no_test():
    w = welch([1.0], [2.0])
    assert w["t"] is None and w["p"] is None and not w["significant"] and w["standard_error"] == 0.0
    assert standard_error([3.0]) == 0.0
    m = mean_se([1.0, 3.0])
    assert m["mean"] == 2.0 and m["se"] == pytest.approx(1.0) and m["n"] == 2
