"""The `general` environment under both tracker programs: the Horner sums stored
(dpdjax.estimator._STORE_SUMS = True) or recomputed by XLA's fusion (False, the former program),
on the same random maps, starts, noise and uniform random actions (N episodes x t_max steps).

    PYTHONPATH=. .venv/bin/python docs/figures/generalization/general_cli_seed0/stored_sums/same_model_rollout.py 512 0

Prints whether the true bounds agree, how far the two tracker estimates are apart at some steps
and the mean estimate errors; output in same_model.txt."""
import sys, numpy as np, jax
from dpdjax import estimator
from dpdjax.config import PRESETS
from dpdjax import train as T

cfg = PRESETS["general"].config
parts = T.make_components(cfg)
env = parts.env
N, S = int(sys.argv[1]) if len(sys.argv) > 1 else 512, cfg.env.t_max

def run(key):
    kw, kr, ks = jax.random.split(key, 3)
    params = T.sample_env_params(parts, kw, N)
    obs, state = jax.vmap(env.reset)(jax.random.split(kr, N), params)
    def body(state, k):
        ka, ke = jax.random.split(k)
        a = jax.random.randint(ka, (N, cfg.env.n_stations), 0, cfg.env.n_actions)
        obs, state, r, done, info = jax.vmap(env.step)(jax.random.split(ke, N), state, a, params)
        return state, (info["estimate_error"], state.estimate, info["bound"])
    return jax.lax.scan(body, state, jax.random.split(ks, S))[1]

out = {}
for flag in (False, True):
    estimator._STORE_SUMS = flag
    f = jax.jit(run)  # traced anew under each flag
    out[flag] = [np.asarray(x) for x in f(jax.random.PRNGKey(int(sys.argv[2]) if len(sys.argv) > 2 else 0))]
e0, p0, b0 = out[False]; e1, p1, b1 = out[True]
print("bound equal:", np.array_equal(b0, b1))
d = np.linalg.norm(p0 - p1, axis=-1)  # [S, N]
for t in (0, 1, 4, 9, 24, 49, 99):
    print(f"step {t+1:3d}: |est diff| median {np.median(d[t]):.3g} m, p99 {np.quantile(d[t], .99):.3g}, "
          f">1 m {np.mean(d[t] > 1):.3f} | error former {e0[t].mean():.2f} stored {e1[t].mean():.2f} m "
          f"(median {np.median(e0[t]):.2f} / {np.median(e1[t]):.2f})")
diff = (e1 - e0).mean(0)  # per episode, mean over steps
print(f"per-episode mean error, stored minus former: {diff.mean():+.4f} +- {diff.std(ddof=1)/np.sqrt(N):.4f} m (n={N})")
