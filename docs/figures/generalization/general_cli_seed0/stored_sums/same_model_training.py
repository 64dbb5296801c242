"""`general`'s training program under both tracker programs (stored Horner sums or recomputed,
dpdjax.estimator._STORE_SUMS): one sampled rollout from the same initial parameters and key, and
the parameters after UPDATES updates of the compiled chunk, compared leaf by leaf.

    PYTHONPATH=. .venv/bin/python docs/figures/generalization/general_cli_seed0/stored_sums/same_model_training.py 1

Output in same_model.txt."""
import sys, numpy as np, jax
from dpdjax import estimator
from dpdjax.config import PRESETS
from dpdjax.train import init_runner, make_chunk, make_components, rollout
cfg, hp = PRESETS["general"].config, PRESETS["general"].hparams
parts = make_components(cfg)
runner = init_runner(parts, jax.random.PRNGKey(0), hp)
res = {}
for flag in (False, True):
    estimator._STORE_SUMS = flag
    ro = jax.jit(lambda p, k: rollout(parts, p, k, n_envs=cfg.n_envs))
    tr = jax.device_get(ro(runner.params, jax.random.PRNGKey(3)))
    ch = make_chunk(cfg, int(sys.argv[1]))
    r2, m = jax.device_get(ch(runner, hp))
    res[flag] = (tr, r2.params, m)
(t0, p0, m0), (t1, p1, m1) = res[False], res[True]
leaves = lambda x: jax.tree_util.tree_leaves_with_path(x)
for (path, a), (_, b) in zip(leaves(t0), leaves(t1)):
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "fc":
        print("traj", jax.tree_util.keystr(path), a.shape, "equal" if np.array_equal(a, b) else f"max diff {np.nanmax(np.abs(a-b)):.3g}")
diffs = [float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for (_, a), (_, b) in zip(leaves(p0), leaves(p1))]
print("params max |diff| after", sys.argv[1], "updates:", max(diffs), "leaves differing", sum(d > 0 for d in diffs), "/", len(diffs))
