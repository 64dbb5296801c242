"""Train the `general` preset for several seeds vmapped in one program, keeping every update's
parameters over the last WINDOW updates, to score other parameter averages offline.

    PYTHONPATH=. python docs/figures/generalization/averaging/train_window.py --seeds 5 6 7 --out runs/avg
        [--former]    # the tracker's Horner sums recomputed by XLA's fusion (estimator._STORE_SUMS = False)

The moving average (TrainConfig.param_average) is never read by training, so an average of
the saved per-update parameters is exactly what training with that average would deploy, to
float32 rounding (an exponential average with rate rho is started from the preset's own
average at the window's first update: rho**WINDOW of its weight is that start).
Writes OUT/window.npz (per-update parameters [seeds, WINDOW, ...] flattened per leaf, the
preset's average at the window's start and at the end, the final parameters) and
OUT/progress.json (updates done, training metrics), both rewritten every SAVE_EVERY updates.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax import estimator
from dpdjax.config import PRESETS
from dpdjax.train import init_runner, make_components, update_step

CHUNK = 25


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="+", required=True)
    p.add_argument("--window", type=int, default=800)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--former", action="store_true")
    a = p.parse_args()
    estimator._STORE_SUMS = not a.former
    a.out.mkdir(parents=True, exist_ok=True)
    cfg, hp = PRESETS["general"].config, PRESETS["general"].hparams
    parts = make_components(cfg)
    n, start = cfg.n_updates, cfg.n_updates - a.window
    assert n % CHUNK == 0 and start % CHUNK == 0

    def chunk(runner):
        def body(r, _):
            r, m = update_step(parts, r, hp)
            return r, (m["final_bound"], r.params)
        return jax.lax.scan(body, runner, None, length=CHUNK)

    keys = jnp.stack([jax.random.PRNGKey(s) for s in a.seeds])
    runner = jax.jit(jax.vmap(lambda k: init_runner(parts, k, hp)))(keys)
    step = jax.jit(jax.vmap(chunk))
    leaves0, treedef = jax.tree_util.tree_flatten(runner.params)
    window = [[] for _ in leaves0]
    bounds, avg_start, t0 = [], None, time.perf_counter()

    def save(done):
        np.savez(a.out / "window.npz", **{f"w{i}": np.concatenate(w, 1) for i, w in enumerate(window) if w},
                 **{f"a0_{i}": x for i, x in enumerate(avg_start or [])},
                 **{f"aend_{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(runner.average))},
                 **{f"p_{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(runner.params))})
        (a.out / "progress.json").write_text(json.dumps(dict(
            seeds=a.seeds, former=a.former, updates_done=done, window_start=start, window=a.window, chunk=CHUNK,
            treedef=str(treedef), wall_s=time.perf_counter() - t0,
            final_bound=np.concatenate(bounds, 1).tolist() if bounds else [])))

    for done in range(0, n, CHUNK):
        if done == start:
            avg_start = [np.asarray(x) for x in jax.tree_util.tree_leaves(runner.average)]
        runner, (fb, params) = step(runner)
        bounds.append(np.asarray(fb))
        if done >= start:
            for w, x in zip(window, jax.tree_util.tree_leaves(params)):
                w.append(np.asarray(x))
        if (done + CHUNK) % 200 == 0 or done + CHUNK == n:
            save(done + CHUNK)
            print(f"{done + CHUNK} updates, {time.perf_counter() - t0:.0f} s, final bound "
                  f"{np.asarray(fb)[:, -1].round(3).tolist()}", flush=True)


if __name__ == "__main__":
    main()
