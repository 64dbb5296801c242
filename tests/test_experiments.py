"""The paper-figure experiments (``python -m experiments.X``) on their quick preset: their outputs,
and the numbers in them recomputed independently, from the per-item values they list, from the
trained runs' own metrics, or from the library (bounds and noise rises of listed geometries).

All four share one quick training through a module-scoped cache directory; three run
in-process (sharing compiled functions), fig5 runs as a subprocess, as a user would run it.
"""

import importlib
import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy import stats as scipy_stats

from dpdjax.baselines import bound_of
from dpdjax.physics import World
from experiments.presets import EXPERIMENT_PRESETS
from experiments.runs import trained_runs

ROOT = Path(__file__).resolve().parents[1]
QUICK = EXPERIMENT_PRESETS["quick"]
ORACLE = "gradient (true world, oracle)"
bound_on = jax.jit(bound_of)  # the library's error bound of geometries [..., L, 2] on a world


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("experiments_cache")


def run_main(name, out, cache):
    module = importlib.import_module(f"experiments.{name}")
    module.main(["--preset", "quick", "--out", str(out), "--cache", str(cache)])
    return json.loads((out / f"{name}.json").read_text())


def quick_runs(variant, seeds, cache):
    """The cached quick runs (loaded, not retrained)."""
    return trained_runs(QUICK, variant, seeds, runs=Path("unused"), cache=cache)


def last_tenth(x):
    """Mean over the last 10% of a per-update series (rounded, at least one)."""
    x = np.asarray(x, np.float64)
    return x[-max(1, int(round(0.1 * len(x)))):].mean()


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
    expected = {"agents with messages", "naive agents", ORACLE, "GA (empirical)", "PSO (empirical)",
                "gradient (empirical)", "circle rule"}
    assert set(r["claim_iii"]) == expected
    world = World.default()
    names = sorted(r["methods"])
    st = np.stack([np.asarray(r["methods"][n]["stations_m"], np.float32) for n in names])  # [methods, 3, 2]
    assert st.shape == (len(names), 3, 2) and np.all(np.abs(st) <= 5000.0 + 1e-3)
    assert np.all(np.hypot(st[..., 0], st[..., 1]) >= 999.0)  # outside the forbidden disc
    # The listed geometries (rounded to 0.1 m) give back the listed bounds and noise rises.
    np.testing.assert_allclose(bound_on(world, st), [r["methods"][n]["bound_true_m"] for n in names], rtol=2e-3)
    np.testing.assert_allclose(bound_on(world.empirical(), st), [r["methods"][n]["bound_empirical_m"] for n in names],
                               rtol=2e-3)
    np.testing.assert_allclose(world.noise_db(st), [r["methods"][n]["noise_rise_db"] for n in names], atol=0.02)
    oracle_keys = r["methods"][ORACLE]["over_keys"]["bound_true_m"]
    assert r["oracle_bound_m"] == oracle_keys["min"]
    for name, m in r["methods"].items():
        assert 0 < m["bound_true_m"] < 1e4, name
        # The true world only adds noise to the empirical model: its bound can only be larger.
        assert m["bound_true_m"] >= m["bound_empirical_m"] * (1 - 1e-5), name
        assert m["stations_in_low_snr"] == sum(d > 3.0 for d in m["noise_rise_db"]) == sum(m["in_low_snr"]), name
        np.testing.assert_allclose(m["ratio_to_oracle"], m["bound_true_m"] / r["oracle_bound_m"], rtol=1e-9)
        c = r["claim_iii"][name]
        over = m.get("over_episodes") or m["over_keys"]
        assert c["mean_bound_true_m"] == over["bound_true_m"]["mean"], name
        assert over["bound_true_m"]["min"] <= m["bound_true_m"] <= over["bound_true_m"]["max"], name
        assert 0 <= c["mean_stations_in_low_snr"] <= 3
    assert r["methods"]["agents with messages"]["over_episodes"]["n"] == QUICK.train.eval_episodes
    assert oracle_keys["n"] == QUICK.n_static
    assert all_finite(r)


def test_fig6_episode(tmp_path, cache):
    r = run_main("fig6_episode", tmp_path, cache)
    assert_png(tmp_path / "fig6_episode.png")
    T, E = QUICK.train.env.t_max, QUICK.episodes
    bound, rmse = np.asarray(r["bound_m"]), np.asarray(r["rmse_m"])  # [E, T]
    assert bound.shape == rmse.shape == (E, T)
    assert np.all(bound > 0) and np.all(rmse > 0)
    # The bounds belong to the listed geometries after each step (rounded to 0.1 m).
    stations = np.asarray(r["stations_m"], np.float32)  # [E, T, 3, 2]
    np.testing.assert_allclose(bound_on(World.default(), stations), bound, rtol=2e-3)
    # Root mean squares over episodes, and the claim's ratio, from the per-episode values.
    bound_rms, rmse_rms = np.sqrt((bound ** 2).mean(0)), np.sqrt((rmse ** 2).mean(0))
    np.testing.assert_allclose(r["bound_rms_m"], bound_rms, rtol=1e-6)
    np.testing.assert_allclose(r["rmse_rms_m"], rmse_rms, rtol=1e-6)
    np.testing.assert_allclose(r["ratio_per_step"], rmse_rms / bound_rms, rtol=1e-6)
    c = r["claim_ii"]
    k = c["final_steps"]
    assert k == min(10, T)
    np.testing.assert_allclose(c["rmse_over_bound_final_steps"],
                               np.sqrt((rmse[:, -k:] ** 2).mean() / (bound[:, -k:] ** 2).mean()), rtol=1e-6)
    np.testing.assert_allclose(c["rmse_over_bound_first_steps"],
                               np.sqrt((rmse[:, :k] ** 2).mean() / (bound[:, :k] ** 2).mean()), rtol=1e-6)
    # The estimator is efficient away from the threshold (tests/test_estimator.py); N_est = 100.
    assert 0.7 < c["rmse_over_bound_final_steps"] < 1.4, c
    assert np.all((0.25 < np.asarray(r["ratio_per_step"])) & (np.asarray(r["ratio_per_step"]) < 5.0))
    values = np.asarray(r["values"])
    assert values.shape == (E, T, 3) and np.all(np.isfinite(values))
    low, noise = np.asarray(r["in_low_snr"]), np.asarray(r["noise_rise_db"])  # noise rounded to 1e-3 dB
    clear = np.abs(noise - 3.0) > 1e-3
    np.testing.assert_array_equal(low[clear], noise[clear] > 3.0)
    assert r["value_summary"]["n_low_station_steps"] == int(low.sum())
    # Claim (ii) with seeds as the unit: every seed, claim_ii_episodes episodes, every step.
    a = r["claim_ii_all_seeds"]
    assert a["seeds"] == list(QUICK.seeds) and [p["seed"] for p in a["per_seed"]] == list(QUICK.seeds)
    assert a["episodes_per_seed"] == QUICK.claim_ii_episodes and a["n_est"] == QUICK.claim_ii_n_est
    for p in a["per_seed"]:
        assert p["n_all"] == T * QUICK.claim_ii_episodes == p["n_low_snr_steps"] + p["n_clear_steps"]
        assert p["n_first_steps"] == p["n_final_steps"] == k * QUICK.claim_ii_episodes
        assert 0.25 < p["all"] < 5.0 and 0.25 < p["final_steps"] < 5.0, p
        assert (p["low_snr_steps"] is None) == (p["n_low_snr_steps"] == 0)
    # seed 0's first episodes are the figure's: at least the figure's low-SNR steps
    assert a["per_seed"][0]["n_low_snr_steps"] >= int(low.any(-1).sum())
    for name, v in a["over_seeds"].items():
        vals = np.array([p[name] for p in a["per_seed"] if p[name] is not None])
        np.testing.assert_allclose([v["mean"], v["se"]], [vals.mean(), vals.std(ddof=1) / np.sqrt(vals.size)],
                                   rtol=1e-9, err_msg=name)
        assert v["n"] == vals.size
    assert all_finite({k: v for k, v in r.items() if k != "value_summary"})


def test_compare_methods(tmp_path, cache):
    r = run_main("compare_methods", tmp_path, cache)
    assert_png(tmp_path / "compare_methods.png")
    assert "| method |" in (tmp_path / "compare_methods.md").read_text()
    agents = ("agents with messages (3 seeds)", "naive agents (3 seeds)", "agents with messages, no IB term (1 seed)")
    others = (ORACLE, "gradient (empirical)", "GA (empirical)", "PSO (empirical)", "circle rule", "random placement",
              "random policy (same starts)", "start geometry")
    for world, heldout in (("default map", False), ("held-out random maps", True)):
        w = r["worlds"][world]
        rows, oracle = w["rows"], np.asarray(w["oracle_bound_m"])
        assert set(rows) == set(agents + others), world
        for key, row in rows.items():
            # mean, std and the ratio to the oracle from the values they are over
            v = np.asarray(row["values"])
            assert np.all(v > 0) and np.all(np.isfinite(v)), (world, key)
            np.testing.assert_allclose(row["mean"], v.mean(), rtol=1e-9, err_msg=f"{world}: {key}")
            np.testing.assert_allclose(row["std"], v.std(), rtol=1e-9, atol=1e-12, err_msg=f"{world}: {key}")
            ratio = (v / oracle).mean() if heldout else v.mean() / oracle[0]
            np.testing.assert_allclose(row["ratio_to_oracle"], ratio, rtol=1e-9, err_msg=f"{world}: {key}")
            if heldout:
                assert v.size == w["n_maps"] == QUICK.n_static, (world, key)
        starts = QUICK.train.eval_episodes
        if heldout:
            np.testing.assert_array_equal(oracle, rows[ORACLE]["values"])  # the reference of every map
            assert w["starts_per_map"] == QUICK.starts_per_map
        else:
            assert oracle.size == 1 and oracle[0] == min(rows[ORACLE]["values"])  # the best optimiser key
            assert len(rows[ORACLE]["values"]) == QUICK.n_static
            assert len(rows["random placement"]["values"]) == QUICK.n_static * QUICK.static.n_random
            assert len(rows["start geometry"]["values"]) == starts
            for key in agents:
                assert len(rows[key]["values"]) == len(rows[key]["seeds"]) * starts, key
                np.testing.assert_allclose(np.mean(rows[key]["per_seed"]), rows[key]["mean"], rtol=1e-9)
        assert rows["random placement"]["mean"] > rows[ORACLE]["mean"]
        for key in agents + (ORACLE,):
            assert 0.0 <= rows[key]["shared_position"] <= 1.0, (world, key)
    # Claim (iii): low-SNR fractions per unit, and the held-out differences paired by map (scipy as reference)
    for world, heldout in (("default map", False), ("held-out random maps", True)):
        c3 = r["worlds"][world]["claim_iii"]
        for name, f in c3["fractions"].items():
            v = np.asarray(f["values"])
            assert np.all((0 <= v) & (v <= 1)) and f["mean"] == pytest.approx(v.mean()), (world, name)
            seeds_of = {"agents with messages": len(QUICK.seeds), "naive agents": len(QUICK.seeds),
                        "agents with messages, no IB term": 1}
            assert f["n"] == (QUICK.n_static if heldout or name not in seeds_of else seeds_of[name]), (world, name)
        if heldout:
            fr = c3["fractions"]
            for key, d in c3["paired_by_map"].items():
                a_name, b_name = key.split(" - ", 1)
                a, b = np.asarray(fr[a_name]["values"]), np.asarray(fr[b_name]["values"])
                assert d["difference"] == pytest.approx((a - b).mean()) and d["n"] == QUICK.n_static
                if d["t"] is not None:
                    ref = scipy_stats.ttest_rel(a, b)
                    np.testing.assert_allclose([d["t"], d["p"]], [ref.statistic, ref.pvalue], rtol=1e-8)
    assert "claim (iii)" in (tmp_path / "compare_methods.md").read_text()
    # Message sizes: the trained runs' own metrics, mean over the last 10% of updates, then seeds.
    m = r["messages"]
    for variant, label in zip(("comm", "naive", "comm_noib"), agents):
        runs = quick_runs(variant, m[variant]["seeds"], cache)
        for field, metric in (("message_bits", "message_bits"), ("message_active_dims", "message_active_dims"),
                              ("ib_loss_final", "ib_loss")):
            want = np.mean([last_tenth(run.metrics[metric]) for run in runs])
            np.testing.assert_allclose(m[variant][field], want, rtol=1e-6, err_msg=f"{variant}: {field}")
        assert m[variant]["ib_lambda"] == runs[0].hparams.ib_lambda
        for world in r["worlds"].values():
            assert world["rows"][label]["message_bits"] == m[variant]["message_bits"]
    assert m["comm"]["ib_lambda"] == QUICK.hparams.ib_lambda > 0 and m["comm_noib"]["ib_lambda"] == 0.0
    # Naive agents send nothing: the trainer's metrics say 0 bits; the agents with messages send some.
    assert m["naive"]["message_bits"] == 0.0 and m["naive"]["message_active_dims"] == 0.0
    assert m["comm"]["message_bits"] > 0 and 0 <= m["comm"]["message_active_dims"] <= m["comm"]["message_dim"]
    assert all_finite(r)


def test_fig5_learning_curves_with_python_m(tmp_path, cache):
    proc = subprocess.run([sys.executable, "-m", "experiments.fig5_learning_curves", "--preset", "quick",
                           "--out", str(tmp_path), "--cache", str(cache)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "claim (i)" in proc.stdout
    assert_png(tmp_path / "fig5_learning_curves.png")
    r = json.loads((tmp_path / "fig5_learning_curves.json").read_text())
    n = r["n_updates"]
    assert n == QUICK.train.n_updates
    per_seed = {}
    for v in ("comm", "naive"):
        runs = quick_runs(v, QUICK.seeds, cache)
        fr = r["variants"][v]["final_return"]
        # per-seed final returns from the runs' own training metrics
        per_seed[v] = np.array([last_tenth(run.metrics["episode_return"]) for run in runs])
        np.testing.assert_allclose(fr["per_seed"], per_seed[v], rtol=1e-9)
        np.testing.assert_allclose(fr["mean"], per_seed[v].mean(), rtol=1e-9)
        np.testing.assert_allclose(fr["std"], per_seed[v].std(ddof=1), rtol=1e-9)
        assert fr["mean"] < 0  # returns are sums of -log10(B / 1 m), B > 1 m
        curves = np.stack([run.metrics["episode_return"] for run in runs])
        np.testing.assert_allclose(r["variants"][v]["curves"]["episode_return"]["mean"], curves.mean(0), rtol=1e-6)
        np.testing.assert_allclose(r["variants"][v]["curves"]["episode_return"]["std"], curves.std(0),
                                   rtol=1e-6, atol=1e-9)
    c = r["claim_i"]
    pc, pn = per_seed["comm"], per_seed["naive"]
    d = pc.mean() - pn.mean()
    se = np.sqrt(pc.var(ddof=1) / pc.size + pn.var(ddof=1) / pn.size)
    np.testing.assert_allclose(c["difference"], d, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c["standard_error"], se, rtol=1e-9)
    np.testing.assert_allclose(c["t_statistic"], d / se, rtol=1e-9)
    assert c["messages_better"] == bool(d > 0) and c["messages_better_by_2se"] == bool(d > 2 * se)
    # Welch's test on seeds, for the training rollouts and for the greedy policy (scipy as the reference)
    ref = scipy_stats.ttest_ind(pc, pn, equal_var=False)
    np.testing.assert_allclose([c["welch"]["t"], c["welch"]["p"]], [ref.statistic, ref.pvalue], rtol=1e-8)
    g = r["claim_i_greedy"]
    gc, gn = np.asarray(g["per_seed"]["comm"]), np.asarray(g["per_seed"]["naive"])
    assert gc.shape == gn.shape == (len(QUICK.seeds),) and np.all(gc > 0) and np.all(gn > 0)
    ref = scipy_stats.ttest_ind(gc, gn, equal_var=False)
    np.testing.assert_allclose([g["welch"]["t"], g["welch"]["p"]], [ref.statistic, ref.pvalue], rtol=1e-8)
    assert g["welch"]["significant"] == (ref.pvalue < 0.05)
    (line,) = [l for l in proc.stdout.splitlines() if l.startswith("claim (i), greedy policy")]
    assert ("NOT significant" in line) == (not g["welch"]["significant"]), line
    ib = np.stack([run.metrics["ib_loss"] for run in quick_runs("comm", QUICK.seeds, cache)])
    k = max(1, n // 10)
    np.testing.assert_allclose([r["ib_loss_first_10pct"], r["ib_loss_last_10pct"]],
                               [ib[:, :k].mean(), ib[:, -k:].mean()], rtol=1e-6)
    assert r["ib_loss_first_10pct"] > 0
    assert all_finite({k: v for k, v in r.items() if k != "claim_i"})


def test_ablation_groups_variants_by_program():
    """Variants that differ only in HParams share one vmapped program; a TrainConfig change
    (another network or target) gets its own, with the override applied."""
    from experiments import ablation
    base = ablation.PRESETS["test"].config
    groups = ablation.groups(base)
    names = [n for _, ns in groups for n in ns]
    assert sorted(names) == sorted(ablation.ABLATIONS) and groups[0][1][0] == ablation.DEFAULT
    for config, ns in groups:
        for n in ns:
            cfg_over, hp_over, _ = ablation.ABLATIONS[n]
            assert all(getattr(config, k) == v for k, v in cfg_over.items()), n
            assert cfg_over or config == base, n  # HParams-only variants run the default's program
    assert {n for _, ns in groups for n in ns if not ablation.ABLATIONS[n][0]} == set(groups[0][1])
    assert ablation.verdict(dict(p=0.2, significant=False, difference=0.1)) == "not separated"
    assert ablation.verdict(dict(p=0.01, significant=True, difference=0.1)) == "literal choice worse"
    # --runs: the default is the training CLI's directory; every variant has its own, per seed
    dirs = {ablation.run_dir(Path("R"), "paper", n, s) for n in ablation.ABLATIONS for s in (0, 1)}
    assert ablation.run_dir(Path("R"), "paper", ablation.DEFAULT, 3) == Path("R/paper_comm_s3")
    assert len(dirs) == 2 * len(ablation.ABLATIONS)


def test_ablation_runs_a_variant_and_tests_it_against_the_default(tmp_path):
    """One variant on the test preset (it shares the default's compile): per-seed greedy bounds,
    Welch's test against the default (scipy as reference), the table and the figure."""
    from experiments import ablation
    r = ablation.main(["--training", "test", "--out", str(tmp_path), "--seeds", "0", "1", "--fast-compile",
                       "--variants", "no ratio clip", "no entropy bonus", "--against", "no ratio clip"])
    assert list(r["rows"]) == ["default", "no ratio clip", "no entropy bonus"] and len(r["wall_s"]["groups"]) == 1
    base = np.asarray(r["rows"]["default"]["final_bound_m"]["per_seed"])
    assert base.shape == (2,) and base[0] != base[1] and np.all(base > 0)  # two seeds, two runs
    row = r["rows"]["no ratio clip"]
    b = np.asarray(row["final_bound_m"]["per_seed"])
    assert b.shape == (2,) and np.all(b > 0) and row["final_bound_m"]["mean"] == pytest.approx(b.mean())
    assert row["hparams_overrides"] == {"clip_eps": 1e6}
    w, ref = row["vs_default"], scipy_stats.ttest_ind(b, base, equal_var=False)
    if w["t"] is not None:
        np.testing.assert_allclose([w["t"], w["p"]], [ref.statistic, ref.pvalue], rtol=1e-8)
    assert row["verdict"] == ablation.verdict(w)
    # --against: every other variant (the default included) tested against "no ratio clip" too
    assert "vs_against" not in row
    for name in ("default", "no entropy bonus"):
        other = np.asarray(r["rows"][name]["final_bound_m"]["per_seed"])
        w2, ref2 = r["rows"][name]["vs_against"]["no ratio clip"], scipy_stats.ttest_ind(other, b, equal_var=False)
        np.testing.assert_allclose(w2["difference"], other.mean() - b.mean(), rtol=1e-12)
        if w2["t"] is not None:
            np.testing.assert_allclose([w2["t"], w2["p"]], [ref2.statistic, ref2.pvalue], rtol=1e-8)
    assert "| no ratio clip |" in (tmp_path / "ablation.md").read_text()
    assert " vs no ratio clip (m), p |" in (tmp_path / "ablation.md").read_text()
    with pytest.raises(SystemExit):
        ablation.main(["--training", "test", "--out", str(tmp_path), "--variants", "no ratio clip",
                       "--against", "no entropy bonus"])  # --against must be one of the variants
    assert (tmp_path / "ablation.png").stat().st_size > 10_000


def test_a_finished_run_of_an_older_config_is_reused_not_refused(tmp_path):
    """train_run_dir compares configs after filling in fields added since a run was written
    (its config.json lacks them): a finished run of the same setup is reused, another seed is
    refused."""
    from dpdjax.config import PRESETS
    from dpdjax.runio import run_config
    from experiments.runs import train_run_dir
    p = PRESETS["test"]
    saved = run_config(p.config, p.hparams, preset="test", seed=0)
    for field in ("trig", "tracker_derivatives", "reset_refine", "materialize", "reset_search"):  # fields added later
        del saved["train"]["env"][field]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    (tmp_path / "summary.json").write_text("{}")
    train_run_dir(tmp_path, p.config, p.hparams, 0, preset="test")  # returns: nothing to train
    with pytest.raises(RuntimeError, match="another config"):
        train_run_dir(tmp_path, p.config, p.hparams, 1, preset="test")
