"""experiments/generalization.py at its quick preset: trained generalists, sense and search and
the model-based baselines on held-out maps, one table with statistics paired by map."""

import json
import re

import numpy as np
import pytest

from dpdjax.config import PRESETS, config_to_dict, hparams_to_dict
from experiments import generalization as g
from experiments.runs import same_training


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
        assert 0.0 <= row["clumped_fraction"] <= 1.0, name
        assert 120.0 - 1e-6 <= row["bearing_gap_deg"] <= 360.0, name  # 3 stations: at least 360 / 3
        if name != g.AGENTS:  # paired by map: the mean difference is the difference of the means
            d = row["minus_agents_paired"]
            assert abs(d["difference"] - (row["ratio_mean"] - methods[g.AGENTS]["ratio_mean"])) < 1e-9
            assert d["n"] == n
            below = np.mean(ratios < np.asarray(methods[g.AGENTS]["ratios"]))
            assert row["maps_below_agents"] == below, name
    assert "maps_below_agents" not in methods[g.AGENTS]
    w = r["messages_vs_naive"]
    assert w["n_a"] == 2 and w["n_b"] == 2  # seeds are the unit
    assert isinstance(r["targets"]["ratio_met"], bool) and isinstance(r["targets"]["below_every_baseline"], bool)
    saved = json.loads((tmp_path / "generalization.json").read_text())
    assert saved["heldout_map_seed"] == 777 and saved["methods"][g.SEARCH]["ratios"] == methods[g.SEARCH]["ratios"]
    md = (tmp_path / "generalization.md").read_text()
    assert "Welch p" in md and "sense and search" in md and "largest bearing gap" in md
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


def test_generalist_curves_score_the_policy_as_it_trains(tmp_path, cache, capsys):
    """experiments/generalist_curves.py: a generalist preset trained from its seed and scored on
    the experiment's held-out maps after every chunk of updates, against the same oracle and
    sense and search as the generalization table; a preset for other maps is refused."""
    from dpdjax.cliutil import run_command
    from dpdjax.config import PRESETS
    from experiments import generalist_curves as gc
    r = gc.main(["--preset", "quick", "--training", "general_quick", "--seeds", "0", "--every", "5",
                 "--out", str(tmp_path), "--cache", str(cache)])
    n = g.GENERALIZATION_PRESETS["quick"].n_static
    (c,) = r["curves"]
    assert [p["update"] for p in c["points"]] == [5, 10] and PRESETS["general_quick"].config.n_updates == 10
    assert c["points"][0]["train_s"] < c["points"][1]["train_s"] == c["train_wall_s"]
    last = c["points"][-1]["params"]  # general_quick keeps no moving average: the parameters are deployed
    assert "average" not in c["points"][-1] and not r["summary"]["average"]
    ratios, search = np.asarray(last["ratios"]), np.asarray(r["search_ratios"])
    assert ratios.shape == search.shape == (n,) and np.all(ratios > 0)
    assert np.isclose(last["minus_search_paired"]["difference"], (ratios - search).mean())
    assert r["summary"]["ratio_mean"] == last["ratio_mean"] and r["summary"]["final_ratio_per_seed"] == [last["ratio_mean"]]
    # the same oracle as the generalization table (one suite cache): that file's test scored it first
    oracle = np.asarray(r["oracle_bound_m"])
    assert oracle.shape == (n,) and np.all(oracle > 0)
    assert 120.0 - 1e-6 <= last["bearing_gap_deg"] <= 360.0 and 0.0 <= last["clumped_fraction"] <= 1.0
    assert set(r["reference_geometry"]) == {g.ORACLE, g.SEARCH}
    assert all(120.0 - 1e-6 <= v["bearing_gap_deg"] <= 360.0 for v in r["reference_geometry"].values())
    assert (tmp_path / "generalist_curves_general_quick.png").stat().st_size > 10_000
    assert "minus sense and search" in (tmp_path / "generalist_curves_general_quick.md").read_text()
    # the deployed policy is kept: scored again on the same maps it gives the same final ratio
    import jax
    from dpdjax.env import EnvParams
    from dpdjax.errors import UsageError
    from dpdjax.evaluation import evaluate, heldout_worlds
    config, params = gc.load_policy(tmp_path / "generalist_curves_general_quick.json", 0)
    q = g.GENERALIZATION_PRESETS["quick"]
    greedy, _ = evaluate(config, params, EnvParams(world=heldout_worlds(n, **q.train.map_kwargs)),
                         jax.random.PRNGKey(q.train.eval_seed))
    np.testing.assert_allclose((np.asarray(greedy.bounds[-1], np.float64) / oracle).mean(), last["ratio_mean"],
                               rtol=1e-6)
    with pytest.raises(UsageError, match="seed 1"):
        gc.load_policy(tmp_path / "generalist_curves_general_quick.json", 1)
    # another key chain: the same training scored on other maps, another oracle; not mergeable
    f = gc.main(["--preset", "quick", "--training", "general_quick", "--seeds", "0", "--every", "5",
                 "--maps-seed", "4321", "--out", str(tmp_path / "f"), "--cache", str(cache)])
    assert f["heldout_map_seed"] == 4321 and r["heldout_map_seed"] == 777
    assert not np.allclose(f["oracle_bound_m"], oracle)
    assert f["curves"][0]["points"][-1]["train_final_bound_m"] == c["points"][-1]["train_final_bound_m"]
    with pytest.raises(UsageError, match="other maps"):
        gc.main(["--preset", "quick", "--training", "general_quick", "--out", str(tmp_path / "fm"), "--cache", str(cache),
                 "--merge", str(tmp_path / "generalist_curves_general_quick.json"), "--maps-seed", "4321"])
    # --rescore: the policy saved after the chain-777 run, scored on chain 4321, is that run's
    # policy on those maps (the same training): the training on chain 4321's final ratio, exactly
    rs = gc.main(["--preset", "quick", "--training", "general_quick", "--out", str(tmp_path / "rs"), "--cache",
                  str(cache), "--rescore", str(tmp_path / "generalist_curves_general_quick.json"), "--maps-seed", "4321"])
    (rc,) = rs["curves"]
    assert rs["rescored"] and rc["rescored_from_map_seed"] == 777 and [p["update"] for p in rc["points"]] == [10]
    assert rc["points"][0]["params"]["ratios"] == f["curves"][0]["points"][-1]["params"]["ratios"]
    assert rc["points"][0]["train_final_bound_m"] == c["points"][-1]["train_final_bound_m"]
    assert rs["summary"]["ratio_mean"] == f["summary"]["ratio_mean"] != r["summary"]["ratio_mean"]
    # a rescored point of a preset with a moving average holds the average alone
    assert gc.deployed_score({"average": {"ratio_mean": 1.0}}) == {"ratio_mean": 1.0}
    assert gc.deployed_score({"params": {"ratio_mean": 2.0}, "average": {"ratio_mean": 1.0}}) == {"ratio_mean": 1.0}
    assert gc.deployed_score(rc["points"][0]) is rc["points"][0]["params"]
    with pytest.raises(UsageError, match="--rescore: .* is not a generalist_curves output of --training general_fast$"):
        gc.main(["--preset", "quick", "--training", "general_fast", "--out", str(tmp_path / "rx"), "--cache", str(cache),
                 "--rescore", str(tmp_path / "generalist_curves_general_quick.json")])
    with pytest.raises(UsageError, match="--rescore: .* is not a generalist_curves output of --training general_quick "
                                         "--naive"):  # the agents with messages are not the naive variant
        gc.main(["--preset", "quick", "--training", "general_quick", "--naive", "--out", str(tmp_path / "rx"),
                 "--cache", str(cache), "--rescore", str(tmp_path / "generalist_curves_general_quick.json")])
    with pytest.raises(UsageError, match="one of them"):
        gc.main(["--preset", "quick", "--training", "general_quick", "--out", str(tmp_path / "rx"), "--cache", str(cache),
                 "--rescore", str(tmp_path / "generalist_curves_general_quick.json"),
                 "--merge", str(tmp_path / "generalist_curves_general_quick.json")])
    # --merge: the same curves from the written file, nothing trained
    m = gc.main(["--preset", "quick", "--training", "general_quick", "--out", str(tmp_path / "m"), "--cache", str(cache),
                 "--merge", str(tmp_path / "generalist_curves_general_quick.json")])
    assert m["curves"] == json.loads(json.dumps(r["curves"])) and m["summary"]["ratio_mean"] == r["summary"]["ratio_mean"]
    assert m["seeds_used"] == [0] and not m["naive"]
    capsys.readouterr()  # those were the agents with messages: not the naive agents' curves
    assert run_command(gc.main, ["--preset", "quick", "--training", "general_quick", "--naive", "--out", str(tmp_path / "n"),
                                 "--cache", str(cache), "--merge", str(tmp_path / "generalist_curves_general_quick.json")]) == 2
    assert capsys.readouterr().err.strip().startswith("error: --merge:")
    # a training preset for other maps (the paper's map distribution without ring regions) is refused
    assert PRESETS["paper_random"].config.map_kwargs != PRESETS["general_quick"].config.map_kwargs
    capsys.readouterr()
    assert run_command(gc.main, ["--preset", "quick", "--training", "paper_random", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --training: paper_random") and "\n" not in err, err
    # experiments.generalization --policies: the saved policies (with messages and naive) scored
    # beside every baseline, nothing trained; the agents' ratios are the curves' last ones (to
    # rounding: the experiment compiles its evaluation with the quick preset's options)
    nv = gc.main(["--preset", "quick", "--training", "general_quick", "--naive", "--seeds", "0", "--every", "10",
                  "--out", str(tmp_path / "nv"), "--cache", str(cache)])
    saved = [str(tmp_path / "generalist_curves_general_quick.json"),
             str(tmp_path / "nv" / "generalist_curves_general_quick_naive.json")]
    t = g.main(["--preset", "quick", "--training", "general_quick", "--out", str(tmp_path / "t"), "--cache", str(cache),
                "--policies", *saved])
    assert t["seeds"] == t["naive_seeds"] == [0] and t["training_preset"] == "general_quick"
    np.testing.assert_allclose(t["methods"][g.AGENTS]["ratios"], last["ratios"], rtol=1e-5)
    np.testing.assert_allclose(t["methods"][g.NAIVE]["ratios"], nv["curves"][0]["points"][-1]["params"]["ratios"],
                               rtol=1e-5)
    np.testing.assert_allclose(t["methods"][g.SEARCH]["ratios"], r["search_ratios"], rtol=1e-5)
    assert t["oracle_bound_m"] == r["oracle_bound_m"]
    assert t["runs"][g.AGENTS] == [str(tmp_path / "generalist_curves_general_quick_s0.msgpack")]
    assert t["messages_vs_naive"]["n_a"] == t["messages_vs_naive"]["n_b"] == 1
    for argv, words in (  # one-line errors naming the flag
            (["--policies", saved[0]], "--policies: no saved policy of the naive agents"),
            (["--policies", *saved, saved[0]], "--policies: seed 0 of the agents with messages twice"),
            (["--policies", *saved, "--seeds", "0", "1"], r"--policies: no saved policy of the agents with messages "
                                                          r"for seeds \[1\] \(saved: \[0\]\)$"),
            (["--policies", str(tmp_path / "t" / "generalization.json")], "--policies: .* is not a generalist_curves "
                                                                           "output of --training general_quick$"),
            (["--policies", str(tmp_path / "rs" / "generalist_curves_general_quick.json"), saved[1]],
             "--policies: .*: no generalist_curves policy of seed 0 beside it")):  # a rescored output saves none
        capsys.readouterr()
        assert run_command(g.main, ["--preset", "quick", "--training", "general_quick", "--out", str(tmp_path / "e"),
                                    "--cache", str(cache), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert re.match(f"error: {words}", err) and "\n" not in err, (words, err)
    # an output saved under another preset name with the same TrainConfig and HParams is the same
    # training (as general and general_long_final); one whose config differs is refused
    import shutil
    from dpdjax.errors import UsageError
    from experiments.runs import policy_runs
    for label, edit, accepted in (("renamed", {}, True), ("other", {"hidden": 7}, False)):
        d = tmp_path / label
        d.mkdir()
        out = json.loads(open(saved[0]).read())
        out["training"] = "general_quick_under_another_name"
        out["training_config"] = dict(out["training_config"], **edit)
        (d / "generalist_curves_general_quick.json").write_text(json.dumps(out))
        shutil.copy(tmp_path / "generalist_curves_general_quick_s0.msgpack", d)
        paths = [str(d / "generalist_curves_general_quick.json"), saved[1]]
        if accepted:
            found = policy_runs(paths, "general_quick")
            assert [run.seed for run in found["comm"]] == [0] and [run.seed for run in found["naive"]] == [0]
        else:
            with pytest.raises(UsageError, match="--policies: .* is not a generalist_curves output of --training general_quick$"):
                policy_runs(paths, "general_quick")


def test_training_override_must_be_for_the_same_maps(tmp_path, capsys):
    """--training: the agents of another preset for the same maps; a preset for other maps, or
    one whose evaluation does not fit the experiment preset's maps, is a one-line error."""
    from dpdjax.cliutil import run_command
    from experiments import presets
    assert g.with_training(g.GENERALIZATION_PRESETS["paper"], None) is g.GENERALIZATION_PRESETS["paper"]
    fast = g.with_training(g.GENERALIZATION_PRESETS["paper"], "general_fast")
    assert isinstance(fast, presets.ExperimentPreset) and fast.training == "general_fast" and fast.n_static == 256
    for training, words in (("paper_random", "--training: paper_random trains 3 stations"),
                            ("general_l4", "--training: general_l4 trains 4 stations"),
                            ("general_fast", "--training: n_static * starts_per_map")):  # 256 episodes, 16 maps
        capsys.readouterr()
        assert run_command(g.main, ["--preset", "quick", "--training", training, "--out", str(tmp_path / training)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {words}") and "\n" not in err, err


def test_an_output_counts_as_a_presets_training_only_with_its_config():
    """same_training: the preset's TrainConfig and HParams under any name; an output saved under
    the name with another recipe (general before it was pipelined) is not that training."""
    def output(name, preset):
        return dict(training=name, training_config=config_to_dict(PRESETS[preset].config),
                    training_hparams=hparams_to_dict(PRESETS[preset].hparams))

    assert same_training(output("general", "general"), "general")
    assert same_training(output("general_pipelined", "general"), "general")  # renamed: the same program
    assert not same_training(output("general", "general_long_final"), "general")  # the former recipe
    assert same_training(output("general", "general_long_final"), "general_long_final")
    assert same_training(dict(training="general"), "general") and not same_training(dict(training="x"), "general")
