"""The paper-figure experiments (experiments/*.py) on their quick preset: outputs and sanity.

All four share one quick training through a module-scoped cache directory; three run
in-process (sharing compiled functions), fig5 runs as a subprocess, as a user would run it.
"""

import importlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # `experiments` is a directory of scripts at the repository root


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("experiments_cache")


def run_main(name, out, cache):
    module = importlib.import_module(f"experiments.{name}")
    module.main(["--preset", "quick", "--out", str(out), "--cache", str(cache)])
    return json.loads((out / f"{name}.json").read_text())


def all_finite(x):
    if isinstance(x, dict):
        return all(all_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(all_finite(v) for v in x)
    if isinstance(x, float):
        return math.isfinite(x)
    return True


def assert_png(path):
    assert path.exists() and path.stat().st_size > 10_000, path


def test_fig7_geometry(tmp_path, cache):
    r = run_main("fig7_geometry", tmp_path, cache)
    assert_png(tmp_path / "fig7_geometry.png")
    expected = {"agents with messages", "naive agents", "gradient (true world, oracle)", "GA (empirical)",
                "PSO (empirical)", "gradient (empirical)", "circle rule"}
    assert set(r["claim_iii"]) == expected
    assert r["oracle_bound_m"] > 0
    for name, m in r["methods"].items():
        st = np.asarray(m["stations_m"])
        assert st.shape == (3, 2) and np.all(np.abs(st) <= 5000.0 + 1e-3), name
        assert np.all(np.hypot(st[:, 0], st[:, 1]) >= 999.0), name  # outside the forbidden disc
        assert 0 < m["bound_true_m"] < 1e4 and math.isfinite(m["bound_true_m"]), name
        # The true world only adds noise to the empirical model: its bound can only be larger.
        assert m["bound_true_m"] >= m["bound_empirical_m"] * (1 - 1e-5), name
        assert m["stations_in_low_snr"] == sum(m["in_low_snr"]) == sum(d > 3.0 for d in m["noise_rise_db"]), name
        assert 0 <= r["claim_iii"][name]["mean_stations_in_low_snr"] <= 3
    assert all_finite(r)


def test_fig6_episode(tmp_path, cache):
    r = run_main("fig6_episode", tmp_path, cache)
    assert_png(tmp_path / "fig6_episode.png")
    T = r["meta"]["train_config"]["env"]["t_max"]
    bound, rmse = np.asarray(r["bound_m"]), np.asarray(r["rmse_m"])
    assert bound.shape == rmse.shape == (r["meta"]["episodes"], T)
    assert np.all(bound > 0) and np.all(rmse > 0)
    assert r["meta"]["n_est"] >= 100
    values = np.asarray(r["values"])
    assert values.shape == (r["meta"]["episodes"], T, 3) and np.all(np.isfinite(values))
    c = r["claim_ii"]
    # The estimator is efficient away from the threshold (tests/test_estimator.py); N_est = 100.
    assert 0.7 < c["rmse_over_bound_final_steps"] < 1.4, c
    assert np.all((0.25 < np.asarray(r["ratio_per_step"])) & (np.asarray(r["ratio_per_step"]) < 5.0))
    assert all_finite({k: v for k, v in r.items() if k != "value_summary"})


def test_compare_methods(tmp_path, cache):
    r = run_main("compare_methods", tmp_path, cache)
    assert_png(tmp_path / "compare_methods.png")
    assert "| method |" in (tmp_path / "compare_methods.md").read_text()
    for world in ("default map", "held-out random maps"):
        rows = r["worlds"][world]["rows"]
        for key in ("agents with messages (3 seeds)", "naive agents (3 seeds)",
                    "agents with messages, no IB term (1 seed)", "gradient (true world, oracle)",
                    "gradient (empirical)", "GA (empirical)", "PSO (empirical)", "circle rule", "random placement",
                    "random policy (same starts)", "start geometry"):
            row = rows[key]
            assert row["mean"] > 0 and row["std"] >= 0 and row["std_over"], (world, key)
            assert math.isfinite(row["mean"]) and math.isfinite(row["ratio_to_oracle"]), (world, key)
        assert rows["random placement"]["mean"] > rows["gradient (true world, oracle)"]["mean"]
        for key in ("agents with messages (3 seeds)", "naive agents (3 seeds)", "gradient (true world, oracle)"):
            assert 0.0 <= rows[key]["shared_position"] <= 1.0, (world, key)
    maps = r["worlds"]["held-out random maps"]
    assert maps["n_maps"] == len(maps["oracle_bound_m"]) == 4
    np.testing.assert_allclose(maps["rows"]["gradient (true world, oracle)"]["ratio_to_oracle"], 1.0, rtol=1e-6)
    m = r["messages"]
    assert m["naive"]["message_bits"] == 0.0 and m["comm_noib"]["ib_lambda"] == 0.0
    assert m["comm"]["message_bits"] >= 0 and 0 <= m["comm"]["message_active_dims"] <= m["comm"]["message_dim"]
    assert all_finite(r)


def test_fig5_learning_curves_as_a_script(tmp_path, cache):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "fig5_learning_curves.py"), "--preset", "quick",
                           "--out", str(tmp_path), "--cache", str(cache)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "claim (i)" in proc.stdout
    assert_png(tmp_path / "fig5_learning_curves.png")
    r = json.loads((tmp_path / "fig5_learning_curves.json").read_text())
    n = r["n_updates"]
    for v in ("comm", "naive"):
        fr = r["variants"][v]["final_return"]
        assert len(fr["per_seed"]) == 3 and fr["mean"] < 0  # returns are sums of -log10(B / 1 m), B > 1 m
        assert len(r["variants"][v]["curves"]["episode_return"]["mean"]) == n
    c = r["claim_i"]
    assert isinstance(c["messages_better"], bool) and c["standard_error"] >= 0
    np.testing.assert_allclose(c["difference"], r["variants"]["comm"]["final_return"]["mean"]
                               - r["variants"]["naive"]["final_return"]["mean"], rtol=1e-9, atol=1e-12)
    assert r["ib_loss_first_10pct"] > 0
    assert all_finite({k: v for k, v in r.items() if k != "claim_i"})
