"""experiments/generalization.py at its quick preset: trained generalists, sense and search and
the model-based baselines on held-out maps, one table with statistics paired by map."""

import json

import numpy as np
import pytest

from experiments import generalization as g


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One cache of trained quick generalists and baselines for the file's tests."""
    return tmp_path_factory.mktemp("cache")


def test_quick_preset_scores_every_method_on_heldout_maps(tmp_path, cache):
    r = g.main(["--preset", "quick", "--out", str(tmp_path), "--cache", str(cache)])
    assert r["compared"] is None
    methods = r["methods"]
    assert set(methods) == {g.AGENTS, g.NAIVE, g.SEARCH, g.RANDOM_POLICY, *g.MODEL_METHODS}
    n = g.GENERALIZATION_PRESETS["quick"].n_static
    oracle = np.asarray(r["oracle_bound_m"])
    assert oracle.shape == (n,) and np.all(oracle > 0)
    assert methods[g.ORACLE]["ratio_mean"] == 1.0
    for name, row in methods.items():
        ratios = np.asarray(row["ratios"])
        assert row["n_maps"] == n and ratios.shape == (n,) and np.all(ratios > 0), name
        assert abs(row["ratio_mean"] - ratios.mean()) < 1e-9 and row["ratio_median"] <= row["ratio_p90"] + 1e-12
        assert 0.0 <= row["in_low_snr"] <= 1.0
        if name != g.AGENTS:  # paired by map: the mean difference is the difference of the means
            d = row["minus_agents_paired"]
            assert abs(d["difference"] - (row["ratio_mean"] - methods[g.AGENTS]["ratio_mean"])) < 1e-9
            assert d["n"] == n
    w = r["messages_vs_naive"]
    assert w["n_a"] == 2 and w["n_b"] == 2  # seeds are the unit
    assert isinstance(r["targets"]["ratio_met"], bool) and isinstance(r["targets"]["below_every_baseline"], bool)
    saved = json.loads((tmp_path / "generalization.json").read_text())
    assert saved["heldout_map_seed"] == 777 and saved["methods"][g.SEARCH]["ratios"] == methods[g.SEARCH]["ratios"]
    md = (tmp_path / "generalization.md").read_text()
    assert "Welch p" in md and "sense and search" in md
    for f in ("generalization.png", "generalization_maps.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    assert list(cache.glob("suite-*.npz"))  # the baselines' cache


def test_compare_scores_other_runs_on_the_same_maps(tmp_path, cache):
    """--compare: another run directory scored on the same held-out maps (the trainings and
    the baselines come from the cache of a first call), with Welch's test against the agents."""
    from dpdjax.cli import train_main
    run = tmp_path / "other"
    assert train_main(["--preset", "test", "--out", str(run), "--no-progress"]) == 0
    r = g.main(["--preset", "quick", "--out", str(tmp_path / "a"), "--cache", str(cache),
                "--compare", str(run)])
    c = r["compared"]["runs"][str(run)]
    assert c["seed"] == 0 and c["ratio_mean"] > 0 and np.isfinite(c["ratio_se"])
    assert r["compared"]["minus_agents"]["n_a"] == 1 and r["compared"]["minus_agents"]["n_b"] == 2
    md = (tmp_path / "a" / "generalization.md").read_text()
    assert "minus agents with messages" in md and "minus sense and search, paired by map" in md
    q = r["compared"]["groups"]["other"]["minus_search_paired"]  # the group against the rule, map by map
    ss = np.asarray(r["methods"][g.SEARCH]["ratios"])
    assert q["n"] == r["n_maps"] and np.isclose(q["difference"], np.mean(np.asarray(c["ratios"]) - ss))
