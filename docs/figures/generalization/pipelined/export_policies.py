"""Write the deployed policies of general's pipelined seeds in the format that
``python -m experiments.generalization --policies`` (and ``experiments.generalist_curves
--rescore``) reads: an output of experiments.generalist_curves, one curve per seed reduced to its
last update, with each seed's policy beside it.

    PYTHONPATH=. python docs/figures/generalization/pipelined/export_policies.py \
        --cli runs/pipe/cli_s0 --seeds-run runs/pipe/seeds --out docs/figures/generalization/pipelined/policies

Policies: each ``--cli`` run directory's (``python -m dpdjax.train --preset general_pipelined``;
its newest checkpoint's moving average, the policy the run deploys) and each seed of
``--seeds-run`` (train_seeds.py's policies.npz). Nothing is scored here: the curve's one point
holds the update, the training wall (a run's own; for seeds vmapped in one program, that
program's wall, shared) and the last update's training-rollout final bound.
Writes OUT/generalist_curves_general.json and OUT/generalist_curves_general_s<seed>.msgpack.
"""

from __future__ import annotations

import jax

jax.config.update("jax_num_cpu_devices", 2)  # the checkpoints' template is the staged runner's

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from flax import serialization  # noqa: E402

from dpdjax.config import PRESETS, config_to_dict, hparams_to_dict  # noqa: E402
from dpdjax.runio import CHECKPOINTS, checkpoint_manager, restore_latest  # noqa: E402
from dpdjax.train import init_runner, make_components  # noqa: E402
from experiments.runs import CURVES_EXPERIMENT  # noqa: E402

PRESET = "general"  # general_pipelined's TrainConfig and HParams since 2026-12-25
N_MAPS = 256  # the generalization experiment's paper preset


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--cli", type=Path, nargs="*", default=[])
    p.add_argument("--seeds-run", type=Path, nargs="*", default=[])
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    cfg, hp = PRESETS[PRESET].config, PRESETS[PRESET].hparams
    assert (cfg, hp) == (PRESETS["general_pipelined"].config, PRESETS["general_pipelined"].hparams)
    template = init_runner(make_components(cfg), jax.random.PRNGKey(0), hp)
    treedef = jax.tree_util.tree_structure(template.params)
    curves, params = [], {}
    for run in a.cli:
        seed = json.loads((run / "config.json").read_text())["seed"]
        summary = json.loads((run / "summary.json").read_text())
        step, runner = restore_latest(checkpoint_manager(run / CHECKPOINTS), template)
        assert step == summary["updates"] == cfg.n_updates, (run, step)
        last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
        params[seed] = jax.device_get(runner.policy)
        curves.append(dict(seed=seed, train_wall_s=summary["wall_time_s"], source=str(run),
                           pipeline_devices=summary["pipeline_devices"],
                           points=[dict(update=step, train_s=summary["wall_time_s"],
                                        train_final_bound_m=float(np.mean(last["final_bound"][-1])))]))
    for run in a.seeds_run:
        prog = json.loads((run / "progress.json").read_text())
        assert prog["updates_done"] == prog["updates"] == cfg.n_updates, prog
        z = np.load(run / "policies.npz")
        n = len([k for k in z.files if k.startswith("avg_")])
        for s, seed in enumerate(prog["seeds"]):
            params[seed] = jax.tree_util.tree_unflatten(treedef, [z[f"avg_{i}"][s] for i in range(n)])
            curves.append(dict(seed=seed, train_wall_s=prog["wall_s"], source=f"{run} (seeds {prog['seeds']} vmapped)",
                               pipeline_devices=2,
                               points=[dict(update=prog["updates"], train_s=prog["wall_s"],
                                            train_final_bound_m=float(prog["final_bound"][s][-1]))]))
    curves.sort(key=lambda c: c["seed"])
    a.out.mkdir(parents=True, exist_ok=True)
    name = f"{CURVES_EXPERIMENT}_{PRESET}"
    for seed, tree in params.items():
        (a.out / f"{name}_s{seed}.msgpack").write_bytes(serialization.msgpack_serialize(tree))
    (a.out / f"{name}.json").write_text(json.dumps(dict(
        experiment=CURVES_EXPERIMENT, training=PRESET, naive=False, rescored=False, exported=True,
        written_by="docs/figures/generalization/pipelined/export_policies.py",
        training_config=config_to_dict(cfg), training_hparams=hparams_to_dict(hp), updates=None, n_maps=N_MAPS,
        seeds_used=[c["seed"] for c in curves], curves=curves), indent=1))
    print(f"{len(curves)} policies -> {a.out}")


if __name__ == "__main__":
    main()
