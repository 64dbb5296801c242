"""Sense and search on the 256 held-out maps under disc_moves "project" and "stop".

Usage: PYTHONPATH=. python ss_stop.py SUITE_CACHE.npz
"""
import dataclasses, sys
import jax, numpy as np
from experiments.generalization import GENERALIZATION_PRESETS
from experiments.generalization import run_sense_and_search
from dpdjax.evaluation import heldout_worlds
preset = GENERALIZATION_PRESETS["paper"]
maps = heldout_worlds(preset.n_static, **preset.train.map_kwargs)
key = jax.random.PRNGKey(preset.train.eval_seed)
o = np.load(sys.argv[1])["0/bound_true"]  # the suite cache: the oracle's per-map bounds
for mode in ("project", "stop"):
    train = dataclasses.replace(preset.train, env=dataclasses.replace(preset.train.env, disc_moves=mode))
    ss = run_sense_and_search(train, maps, key, fast_compile=preset.fast_compile)
    r = np.asarray(ss.bounds[-1], np.float64) / o
    print(mode, "sense and search ratio", r.mean().round(4), "+-", (r.std(ddof=1) / np.sqrt(r.size)).round(4), "median", np.median(r).round(3))
