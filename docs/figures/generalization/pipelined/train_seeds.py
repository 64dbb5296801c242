"""Train `general_pipelined` for several seeds vmapped in one program, each update's two halves
on two XLA host devices (dpdjax.stages), and keep each seed's deployed policy.

    PYTHONPATH=. python docs/figures/generalization/pipelined/train_seeds.py --seeds 1 2 3 --out runs/pipe/seeds

Every seed's runner is the one `python -m dpdjax.train --preset general_pipelined --seed S`
trains (init_runner from PRNGKey(S), the same update), vmapped inside each stage. Writes
OUT/policies.npz (per seed the moving average, the policy training deploys, and the last
parameters; leaves flattened in the runner's order) and OUT/progress.json (updates done, wall
seconds, the training rollouts' final bound per update), rewritten every 200 updates.
"""

from __future__ import annotations

import jax

jax.config.update("jax_num_cpu_devices", 2)  # the two stages, before JAX starts its backends

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import PartitionSpec  # noqa: E402

from dpdjax.config import PRESETS  # noqa: E402
from dpdjax.sharding import replicate  # noqa: E402
from dpdjax.stages import stage_mesh, stage_step  # noqa: E402
from dpdjax.train import init_runner, make_components  # noqa: E402

PRESET = "general_pipelined"
CHUNK = 25


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="+", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--updates", type=int, default=None, help="default: the preset's")
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    cfg, hp = PRESETS[PRESET].config, PRESETS[PRESET].hparams
    n = cfg.n_updates if a.updates is None else a.updates
    assert n % CHUNK == 0
    parts = make_components(cfg)
    mesh = stage_mesh()
    spec = PartitionSpec()
    step = jax.shard_map(lambda r: jax.vmap(lambda one: stage_step(parts, one, hp))(r), mesh=mesh,
                         in_specs=(spec,), out_specs=(spec, spec), check_vma=False)

    def chunk(runner):
        def body(r, _):
            r, m = step(r)
            return r, m["final_bound"]
        return jax.lax.scan(body, runner, None, length=CHUNK)

    keys = jnp.stack([jax.random.PRNGKey(s) for s in a.seeds])
    runner = replicate(jax.jit(jax.vmap(lambda k: init_runner(parts, k, hp)))(keys), mesh)
    run = jax.jit(chunk)
    bounds, t0 = [], time.perf_counter()

    def save(done):
        np.savez(a.out / "policies.npz",
                 **{f"avg_{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(runner.average))},
                 **{f"p_{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(runner.params))})
        (a.out / "progress.json").write_text(json.dumps(dict(
            preset=PRESET, seeds=a.seeds, updates_done=done, updates=n, wall_s=time.perf_counter() - t0,
            final_bound=np.concatenate(bounds, 0).T.tolist() if bounds else [])))

    for done in range(0, n, CHUNK):
        runner, fb = run(runner)
        bounds.append(np.asarray(fb))  # [CHUNK, seeds]
        if (done + CHUNK) % 200 == 0 or done + CHUNK == n:
            save(done + CHUNK)
            print(f"{done + CHUNK} updates, {time.perf_counter() - t0:.0f} s, final bound "
                  f"{np.asarray(fb)[-1].round(3).tolist()}", flush=True)


if __name__ == "__main__":
    main()
