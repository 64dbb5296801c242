"""Score `general_pipelined` policies on held-out maps (greedy, 256 maps, two key chains) against
general's seeds.

    PYTHONPATH=. python docs/figures/generalization/pipelined/score_seeds.py \
        --cli runs/pipe/cli_s0 --seeds-run runs/pipe/seeds --out docs/figures/generalization/pipelined

Policies: each ``--cli`` run directory's deployed policy (its newest checkpoint's moving
average) and each seed of ``--seeds-run`` (train_seeds.py's policies.npz). Each map's ratio
to the oracle the committed outputs hold for it (chain 777, the experiment's; chain 9001, the
fresh maps); one committed policy is rescored first to check the pipeline. Then the seeds'
mean ratio on chain 777 against general's thirteen seeds (their committed figures, three
decimals: docs/figures/generalization/curves/compare_recipes.md, averaging/averages.md,
averaging/former_s8_9/averages.md, general_cli_seed0/stored_sums/), Welch's test.
Writes OUT/pipelined.{json,md}.
"""

from __future__ import annotations

import jax

jax.config.update("jax_num_cpu_devices", 2)  # the checkpoints' template is the staged runner's

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from dpdjax.config import PRESETS  # noqa: E402
from dpdjax.env import EnvParams  # noqa: E402
from dpdjax.evaluation import evaluate, heldout_worlds  # noqa: E402
from dpdjax.runio import CHECKPOINTS, checkpoint_manager, restore_latest  # noqa: E402
from dpdjax.train import init_runner, make_components  # noqa: E402
from experiments import stats  # noqa: E402
from experiments.runs import load_policy  # noqa: E402

ROOT = Path("docs/figures/generalization")
ORACLES = {777: ROOT / "generalization.json",
           9001: ROOT / "curves/general_long_final_fresh9001_s0/generalist_curves_general_long_final.json"}
CHECK = (ROOT / "curves/general_long_final_fresh9001_s0/generalist_curves_general_long_final.json", 0,
         {777: 1.098, 9001: 1.111})
# general's seeds on chain 777 (the deployed policy), as committed
GENERAL_777 = {"former program, seeds 0-4": [1.098, 1.101, 1.096, 1.093, 1.095],
               "former program, seeds 8-9": [1.102, 1.084],
               "stored sums, CLI seeds 0-2": [1.110, 1.132, 1.114],
               "stored sums, seeds 5-7": [1.149, 1.097, 1.120]}
PRESET = "general_pipelined"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--cli", type=Path, nargs="*", default=[])
    p.add_argument("--seeds-run", type=Path, nargs="*", default=[])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--from-json", action="store_true", help="recompute the statistics of OUT/pipelined.json, nothing scored")
    a = p.parse_args()
    if a.from_json:
        result = summarize(json.loads((a.out / "pipelined.json").read_text()))
        (a.out / "pipelined.json").write_text(json.dumps(result, indent=1))
        (a.out / "pipelined.md").write_text(render(result))
        print(render(result))
        return
    cfg = dataclasses.replace(PRESETS[PRESET].config, eval_episodes=256)
    hp = PRESETS[PRESET].hparams
    parts = make_components(cfg)
    template = init_runner(parts, jax.random.PRNGKey(0), hp)
    treedef = jax.tree_util.tree_structure(template.params)
    run_eval = jax.jit(lambda params, world, key: evaluate(cfg, params, EnvParams(world=world), key)[0].bounds[-1])
    key = jax.random.PRNGKey(cfg.eval_seed)
    chains = {c: (heldout_worlds(256, **cfg.map_kwargs, seed=c),
                  np.asarray(json.loads(path.read_text())["oracle_bound_m"], np.float64)) for c, path in ORACLES.items()}
    score = lambda params, c: np.asarray(run_eval(params, chains[c][0], key), np.float64) / chains[c][1]
    _, check_params = load_policy(*CHECK[:2])
    check = {c: float(score(check_params, c).mean()) for c in chains}
    print("pipeline check (committed):", {c: (round(v, 4), CHECK[2][c]) for c, v in check.items()}, flush=True)
    assert all(abs(check[c] - CHECK[2][c]) < 6e-4 for c in chains), check

    policies = {}
    for run in a.cli:
        cfg_json = json.loads((run / "config.json").read_text())
        summary = json.loads((run / "summary.json").read_text())
        step, runner = restore_latest(checkpoint_manager(run / CHECKPOINTS), template)
        assert step == cfg.n_updates, (run, step)
        policies[f"CLI seed {cfg_json['seed']}"] = dict(
            params=jax.device_get(runner.policy), wall_time_s=summary["wall_time_s"],
            pipeline_devices=summary.get("pipeline_devices"), seed=cfg_json["seed"])
    for run in a.seeds_run:
        prog = json.loads((run / "progress.json").read_text())
        assert prog["updates_done"] == prog["updates"] == cfg.n_updates, prog
        z = np.load(run / "policies.npz")
        n = len([k for k in z.files if k.startswith("avg_")])
        for s, seed in enumerate(prog["seeds"]):
            policies[f"seed {seed} (vmapped)"] = dict(
                params=jax.tree_util.tree_unflatten(treedef, [z[f"avg_{i}"][s] for i in range(n)]),
                wall_time_s=None, seed=seed, vmapped_wall_s=prog["wall_s"])
    rows = {}
    for name, pol in policies.items():
        r = {c: score(pol["params"], c) for c in chains}
        rows[name] = dict({k: v for k, v in pol.items() if k != "params"},
                          **{f"ratio_{c}": float(r[c].mean()) for c in chains},
                          **{f"se_maps_{c}": stats.standard_error(r[c]) for c in chains},
                          **{f"per_map_{c}": r[c].tolist() for c in chains})
        print(name, {c: round(float(r[c].mean()), 4) for c in chains}, flush=True)
    result = summarize(dict(preset=PRESET, n_maps=256, check=dict(committed=CHECK[2], rescored=check), rows=rows,
                            device=str(jax.devices()[0]), cores=os.cpu_count()))
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "pipelined.json").write_text(json.dumps(result, indent=1))
    (a.out / "pipelined.md").write_text(render(result))
    print(render(result))


def summarize(result: dict) -> dict:
    """``result`` with the statistics over its rows: mean ± s.e. over seeds per chain; Welch's
    test against general's seeds (chain 777); and the seeds' mean ratio per map against every
    method of the experiment's table (ORACLES[777]'s methods, the same maps), paired by map."""
    rows = result["rows"]
    ours = np.array([v["ratio_777"] for v in rows.values()])
    general = np.array(sum(GENERAL_777.values(), []))
    former = np.array(GENERAL_777["former program, seeds 0-4"] + GENERAL_777["former program, seeds 8-9"])
    per_map = np.mean([v["per_map_777"] for v in rows.values()], 0)
    methods = json.loads(ORACLES[777].read_text())["methods"]
    against = {name: dict(ratio_mean=m["ratio_mean"], **stats.paired(per_map, np.asarray(m["ratios"], np.float64)))
               for name, m in methods.items() if name != "gradient (true world, oracle)"}
    return dict(result, over_seeds={c: stats.mean_se([v[f"ratio_{c}"] for v in rows.values()]) for c in ("777", "9001")},
                general_777=GENERAL_777, general_777_all=stats.mean_se(general),
                minus_general_777=stats.welch(ours, general) if len(ours) >= 2 else None,
                minus_general_former_777=stats.welch(ours, former) if len(ours) >= 2 else None,
                seeds_mean_per_map_minus_methods_777=against)


def render(r: dict) -> str:
    lines = [f"`{r['preset']}` on 256 held-out maps, greedy, the deployed policy (the moving average); ratio to "
             "the per-map oracle, mean ± standard error over maps.", "",
             "| policy | training wall (s) | ratio, chain 777 | ratio, chain 9001 |", "| --- | ---: | --- | --- |"]
    for name, v in r["rows"].items():
        wall = f"{v['wall_time_s']:.0f}" if v.get("wall_time_s") else "(vmapped)"
        lines.append(f"| {name} | {wall} | {v['ratio_777']:.3f} ± {v['se_maps_777']:.3f} | "
                     f"{v['ratio_9001']:.3f} ± {v['se_maps_9001']:.3f} |")
    o = r["over_seeds"]
    lines += ["", f"Over seeds (n = {o['777']['n']}): chain 777 {o['777']['mean']:.3f} ± {o['777']['se']:.3f}, "
              f"chain 9001 {o['9001']['mean']:.3f} ± {o['9001']['se']:.3f} (mean ± s.e., seeds the unit)."]
    g = r["general_777_all"]
    lines.append(f"`general`'s thirteen seeds on chain 777: {g['mean']:.3f} ± {g['se']:.3f} (n = {g['n']}).")
    for key, label in (("minus_general_777", "all thirteen"), ("minus_general_former_777", "the former program's seven")):
        w = r.get(key)
        if w:
            lines.append(f"`{r['preset']}` minus `general` ({label}), chain 777: {w['difference']:+.3f} ± {w['standard_error']:.3f}, "
                         f"Welch p = {w['p']:.2g} ({w['n_a']} + {w['n_b']} seeds).")
    lines += ["", f"The seeds' mean ratio per map ({np.mean([v['ratio_777'] for v in r['rows'].values()]):.3f}) minus each "
              "method of the experiment's table (generalization.json, whose agents rows are general_400's), paired by map (chain 777, 256 maps):", "",
              "| method | its ratio | difference ± s.e. (p) | below by > 2 s.e. |", "| --- | --- | --- | --- |"]
    for name, d in r["seeds_mean_per_map_minus_methods_777"].items():
        lines.append(f"| {name} | {d['ratio_mean']:.3f} | {d['difference']:+.3f} ± {d['standard_error']:.3f} "
                     f"(p = {d['p']:.2g}) | {'yes' if -d['difference'] > 2 * d['standard_error'] else 'no'} |")
    lines.append("")
    lines.append(f"Pipeline check: the committed policy rescored {r['check']['rescored']} against {r['check']['committed']}.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
