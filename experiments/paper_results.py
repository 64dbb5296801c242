"""Collect paper-preset training runs and the geometry baselines into one table and figure.

    python experiments/paper_results.py --runs runs --baselines docs/figures/baselines_L3.json \
        --out docs/figures

Reads RUNS/paper_{comm,naive}_s{seed}/summary.json and eval_trajectories.npz (written by
``python -m dpdjax.train --preset paper``), prints a markdown table (mean and std over seeds)
and writes OUT/paper_results.json and OUT/trained_geometry.png (trained agents' trajectories
on the map, with the oracle and GA/PSO-empirical geometries).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re

import numpy as np

from dpdjax.physics import World
from dpdjax.plotting import save_map


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--runs", default="runs")
    p.add_argument("--baselines", default="docs/figures/baselines_L3.json")
    p.add_argument("--out", default="docs/figures")
    a = p.parse_args()
    runs = {}
    for path in sorted(glob.glob(os.path.join(a.runs, "paper_*_s*", "summary.json"))):
        m = re.search(r"paper_(comm|naive)_s(\d+)", path)
        runs.setdefault(m.group(1), {})[int(m.group(2))] = json.load(open(path))
    base = {r["method"]: r for r in json.load(open(a.baselines))["rows"]}
    oracle = base["gradient (true world, oracle)"]["bound_true_m"]
    table = {}
    for variant, seeds in runs.items():
        fb = np.array([s["final_bound_m"] for s in seeds.values()])
        table[variant] = dict(seeds=sorted(seeds), final_bound_m=fb.tolist(), mean=float(fb.mean()),
                              std=float(fb.std()), ratio_to_oracle=(fb / oracle).tolist(),
                              random_bound_m=[s["random_bound_m"] for s in seeds.values()],
                              in_low_snr=[s["final_stations_in_low_snr"] for s in seeds.values()],
                              wall_s=[s["wall_time_s"] for s in seeds.values()],
                              digests=[s["params_digest"][:12] for s in seeds.values()])
    print("| variant | seeds | final bound (m), per seed | mean ± std | / oracle | fraction of stations in low-SNR | train wall (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for v, t in table.items():
        print(f"| {'with messages' if v == 'comm' else 'naive'} | {t['seeds']} | "
              f"{', '.join(f'{x:.3f}' for x in t['final_bound_m'])} | {t['mean']:.3f} ± {t['std']:.3f} | "
              f"{np.mean(t['ratio_to_oracle']):.3f} | {np.mean(t['in_low_snr']):.3f} | "
              f"{', '.join(f'{x:.0f}' for x in t['wall_s'])} |")
    for name in ("gradient (true world, oracle)", "GA (empirical)", "PSO (empirical)", "circle rule"):
        print(f"| {name} | - | {base[name]['bound_true_m']:.3f} | | {base[name]['bound_true_m'] / oracle:.3f} | "
              f"{base[name]['stations_in_low_snr'] / 3:.3f} | |")
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "paper_results.json"), "w") as f:
        json.dump(dict(oracle_bound_m=oracle, variants=table), f, indent=2)
    if "comm" in runs:
        seed = min(runs["comm"])
        tr = np.load(os.path.join(a.runs, f"paper_comm_s{seed}", "eval_trajectories.npz"))
        st = tr["stations"]  # [T, 16, L, 2]
        geoms = {k: np.asarray(base[k]["stations_m"]) for k in
                 ("gradient (true world, oracle)", "GA (empirical)", "PSO (empirical)")}
        save_map(os.path.join(a.out, "trained_geometry.png"), World.default(),
                 trajectories={f"trained agents (episode {i})": st[:, i] for i in range(3)}, geometries=geoms,
                 title="Trained agents (3 evaluation episodes) vs baselines")


if __name__ == "__main__":
    main()
