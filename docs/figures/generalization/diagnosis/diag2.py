"""How the general_fast agents move after step 25: stay fraction, move lengths, slides on the disc edge.

Usage: PYTHONPATH=. python diag2.py RUN_DIR
"""
import sys
from pathlib import Path
import numpy as np
from experiments.runs import load_trained
from dpdjax.evaluation import evaluate, eval_env_params
from dpdjax.env import action_displacements
run = load_trained(Path(sys.argv[1]), "comm")
cfg = run.config
greedy, _ = evaluate(cfg, run.params)
worlds = eval_env_params(cfg).world
em = np.asarray(worlds.emitter)
a = np.asarray(greedy.actions)  # [T, N, L]
moves = np.asarray(action_displacements(cfg.env))
stay = np.linalg.norm(moves, axis=-1) == 0
print("n_actions", len(moves), "stay actions", np.where(stay)[0])
st = np.asarray(greedy.stations)  # [T, N, L, 2] after each step
for lo, hi in ((0, 25), (25, 50), (50, 75), (75, 100)):
    print(f"steps {lo}-{hi}: stay fraction {stay[a[lo:hi]].mean():.3f}, mean move length {np.linalg.norm(moves[a[lo:hi]], axis=-1).mean():.0f} m")
rel = st - em[None, :, None]
r = np.linalg.norm(rel, axis=-1); ang = np.unwrap(np.arctan2(rel[..., 1], rel[..., 0]), axis=0)
edge = r[25:] < 1005
print("fraction of station-steps after 25 on the disc edge (<1005 m):", edge.mean())
print("mean |angle change| per step after step 25 (deg):", np.degrees(np.abs(np.diff(ang[25:], axis=0))).mean())
print("mean |total angle change| 25->100 (deg):", np.degrees(np.abs(ang[-1] - ang[25])).mean())
print("mean |position change| 25->100 (m):", np.linalg.norm(st[-1] - st[25], axis=-1).mean())
low = np.asarray(greedy.in_low_snr)
print("low-SNR fraction at steps 25, 50, 100:", low[24].mean(), low[49].mean(), low[-1].mean())
