"""Where the general_fast agents lose to the oracle on the 256 held-out maps (analysis only).

Usage: PYTHONPATH=. python diag.py RUN_DIR SUITE_CACHE.npz OUT.npz
"""
import sys
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np, optax
from experiments.runs import load_trained
from dpdjax.evaluation import evaluate, eval_env_params
from dpdjax.baselines.common import geometry_bound

run = load_trained(Path(sys.argv[1]), "comm")
cfg = run.config
greedy, rand = evaluate(cfg, run.params)
worlds = eval_env_params(cfg).world
z = np.load(sys.argv[2])
oracle = z["0/bound_true"]; oracle_st = z["0/stations"]
b = np.asarray(greedy.bounds)  # [T, N]
st = np.asarray(greedy.stations)  # [T, N, L, 2]
low = np.asarray(greedy.in_low_snr)  # [T, N, L]
final = b[-1]
r = final / oracle
print("final ratio", r.mean(), "median", np.median(r))
print("best-along-episode ratio", (b.min(0) / oracle).mean())
for t in (49, 69, 79, 89, 94, 98):
    print(f"ratio at step {t+1}", (b[t] / oracle).mean())
# oscillation: how many of the last 10 steps change the bound
print("mean |dlog10 B| over last 10 steps", np.abs(np.diff(np.log10(b[-11:]), axis=0)).mean())
nlow = low[-1].sum(-1)
for k in range(4):
    m = nlow == k
    if m.any():
        print(f"{k} stations low-SNR: {m.sum()} maps, mean ratio {r[m].mean():.3f}")
# local refinement with the true map's gradient from the agents' final stations
def refine(world, s0, steps=300, lr=0.02):
    f = lambda p: jnp.log(geometry_bound(world, world.project(p * 1000.0)))
    opt = optax.adam(lr); x = s0 / 1000.0; state = opt.init(x)
    def body(c, _):
        x, state = c
        g = jax.grad(f)(x)
        u, state = opt.update(g, state)
        x = world.project(optax.apply_updates(x, u) * 1000.0) / 1000.0
        return (x, state), None
    (x, _), _ = jax.lax.scan(body, (x, state), None, steps)
    return geometry_bound(world, x * 1000.0)
ref = np.asarray(jax.jit(jax.vmap(refine))(worlds, jnp.asarray(st[-1])))
print("after local true-gradient refinement from the agents' final stations:", (ref / oracle).mean(),
      "median", np.median(ref / oracle))
rr = ref / oracle
print("maps where refinement reaches <= 1.02:", (rr <= 1.02).mean())
# distances to emitter
em = np.asarray(worlds.emitter)
d_ag = np.linalg.norm(st[-1] - em[:, None], axis=-1); d_or = np.linalg.norm(oracle_st - em[:, None], axis=-1)
print("mean station-emitter distance: agents", d_ag.mean(), "oracle", d_or.mean())
print("median nearest-station distance: agents", np.median(d_ag.min(-1)), "oracle", np.median(d_or.min(-1)))
print("median farthest-station distance: agents", np.median(d_ag.max(-1)), "oracle", np.median(d_or.max(-1)))
# worst decile
w = r > np.percentile(r, 90)
print("worst decile: mean ratio", r[w].mean(), "low-SNR stations", nlow[w].mean(), "vs all", nlow.mean(),
      "refined", rr[w].mean(), "farthest dist", d_ag.max(-1)[w].mean())
np.savez(Path(sys.argv[3]), ratio=r, refined=rr, nlow=nlow,
         bounds=b, stations_final=st[-1])
