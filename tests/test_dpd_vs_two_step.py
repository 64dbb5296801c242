"""experiments.dpd_vs_two_step (issue 18 item 4): the quick preset writes its outputs, both
estimators of every system reach the bound at high SNR on the same data, the errors fall with
SNR, and the threshold rule does what its docstring says."""

import json

import numpy as np
import pytest

from dpdjax import systems
from experiments import dpd_vs_two_step as exp


def test_quick_preset_writes_results_and_both_estimators_reach_the_bound(tmp_path):
    result = exp.main(["--preset", "quick", "--out", str(tmp_path)])
    for name in ("results.json", "table.md", "rmse_vs_snr.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["snrs_db"][0] <= -20 and saved["snrs_db"][-1] >= 20
    table = (tmp_path / "table.md").read_text()
    for system in systems.SYSTEMS:
        assert f"| {system} |" in table, system
        r = saved["systems"][system]
        for est in exp.ESTIMATORS:
            ratio = np.asarray(r[est]["ratio_to_bound"])
            rmse = np.asarray(r[est]["rmse_m"])
            # At the highest SNR both estimators sit on the bound (40 trials: +-11% of noise).
            assert 0.8 <= ratio[-1] <= 1.3, (system, est, ratio)
            assert r[est]["threshold"]["reached"], (system, est)
            # RMSE falls with SNR on average, and over the whole grid.
            assert np.mean(np.diff(np.log(rmse))) < 0 and rmse[-1] < rmse[0], (system, est, rmse)
        # The same data: identical Monte-Carlo draws make the two RMSEs agree closely at high SNR.
        assert abs(r["two_step_over_dpd_rmse"][-1] - 1) < 0.05, (system, r["two_step_over_dpd_rmse"])
    # Known-t0 DPD is far better than the two-step fix at the lowest SNR (-20 dB).
    assert saved["systems"]["dpd"]["two_step_over_dpd_rmse"][0] > 2
    assert result["premise"]["summary"] in table


def test_threshold_rule():
    s = [-20.0, -10.0, 0.0, 10.0]
    t = exp.threshold(s, [3.0, 1.5, 1.1, 1.0])
    assert t["grid_db"] == 0.0 and not t["below_grid"]
    # |log 1.5| -> |log 1.1| crosses log 1.2 at fraction (log 1.5 - log 1.2) / (log 1.5 - log 1.1).
    frac = (np.log(1.5) - np.log(1.2)) / (np.log(1.5) - np.log(1.1))
    assert t["interp_db"] == pytest.approx(-10.0 + 10.0 * frac)
    # Below the bound counts as off it (box-capped RMSE), and leaving and returning is not "on".
    assert exp.threshold(s, [0.3, 1.0, 1.3, 1.1])["grid_db"] == 10.0
    assert exp.threshold(s, [1.0, 1.0, 1.0, 1.0])["below_grid"]
    assert not exp.threshold(s, [1.0, 1.0, 1.0, 1.5])["reached"]
    g = exp.gap_db(exp.threshold(s, [3.0, 1.0, 1.0, 1.0]), exp.threshold(s, [3.0, 3.0, 1.0, 1.0]))
    assert g["grid_db"] == 10.0 and g["qualifier"] == "exact"


def test_bad_preset_values_name_the_field():
    with pytest.raises(ValueError, match="^snrs_db"):
        exp.Preset(name="x", snrs_db=(0.0, -1.0), n_trials=4)
    with pytest.raises(ValueError, match="^n_trials"):
        exp.Preset(name="x", snrs_db=(0.0, 1.0), n_trials=1)
