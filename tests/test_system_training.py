"""experiments/system_training.py at its quick preset: agents trained in each new location
system (the quick training preset per system), every policy scored in every system."""

import json

import numpy as np

from experiments import system_training


def test_quick_preset_trains_and_scores_every_system(tmp_path):
    systems = ["dpd_unknown_t0", "aoa"]
    r = system_training.main(["--preset", "quick", "--out", str(tmp_path), "--systems", *systems,
                              "--seeds", "0", "1"])
    assert r["systems"] == systems and r["seeds"] == [0, 1]
    for tr in systems:
        for seed in (0, 1):
            saved = json.loads((tmp_path / "cache" / f"quick_{system_training.RUN_NAMES[tr]}_s{seed}"
                                / "config.json").read_text())
            assert saved["train"]["env"]["system"] == tr and saved["seed"] == seed
        for ev in systems:
            cell = r["scores"][tr][ev]
            assert cell["n"] == 2 and all(np.isfinite(cell["per_seed"]))
            assert all(0 < b <= r["bound_cap_m"] for b in cell["per_seed"])
            # No policy ends below the best geometry of the system it is scored in.
            assert cell["ratio_to_oracle"] >= 0.99, (tr, ev, cell)
    # The oracle of each system is its own bound: bearings only is the weaker system.
    assert r["oracle_bound_m"]["aoa"] > r["oracle_bound_m"]["dpd_unknown_t0"]
    for ev in systems:
        (other,) = [s for s in systems if s != ev]
        w = r["welch"][ev][other]
        assert w["n_a"] == 2 and w["n_b"] == 2
    md = (tmp_path / "system_training.md").read_text()
    assert "Welch p" in md and "trained for \\ scored in" in md
    assert (tmp_path / "system_training.png").stat().st_size > 10_000
