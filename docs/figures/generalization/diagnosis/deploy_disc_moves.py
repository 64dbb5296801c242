"""The general_fast policy (trained with projected moves) deployed under each disc_moves mode.

Usage: PYTHONPATH=. python deploy_disc_moves.py RUN_DIR SUITE_CACHE.npz
"""
import sys, dataclasses
from pathlib import Path
import numpy as np
from experiments.runs import load_trained
from dpdjax.evaluation import evaluate
run = load_trained(Path(sys.argv[1]), "comm")
o = np.load(sys.argv[2])["0/bound_true"]
for mode in ("project", "stop", "block"):
    cfg = dataclasses.replace(run.config, env=dataclasses.replace(run.config.env, disc_moves=mode))
    g, _ = evaluate(cfg, run.params)
    b = np.asarray(g.bounds)
    r = b / o
    print(mode, "ratio at 25/50/100:", r[24].mean().round(3), r[49].mean().round(3), r[-1].mean().round(3),
          "+-", (r[-1].std() / 16).round(3), "median", np.median(r[-1]).round(3), "low-SNR", np.asarray(g.in_low_snr)[-1].mean().round(3))
