"""Random-policy environment throughput (reward included), env-steps per second.

    python -m benchmarks.env_throughput [--n-envs 1024 4096] [--steps 100]

One env-step = one step of one episode (all L stations move, sense, observe, the central
station refines its DPD estimate, and the reward is computed). Observations are consumed so
that XLA cannot drop them as dead code.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from dpdjax.env import EnvConfig, LocationEnv


def make_rollout(env, params, n_envs: int, steps: int):
    def rollout(key):
        k0, key = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n_envs), params)

        def body(state, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (n_envs, env.config.n_stations), 0, env.config.n_actions)
            obs, state, r, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, n_envs), state, a, params)
            # Consume the observations and the DPD estimate too, or XLA drops them as dead code.
            return state, r.mean() + 0.0 * (obs.central.sum() + obs.agents.sum() + state.estimate.sum())

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    return jax.jit(rollout)


def measure(n_envs: int, steps: int = 100, repeats: int = 3) -> dict:
    env = LocationEnv(EnvConfig(t_max=steps))
    params = env.default_params()
    f = make_rollout(env, params, n_envs, steps)
    t0 = time.perf_counter()
    jax.block_until_ready(f(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(jax.random.PRNGKey(i + 1)))
        best = min(best, time.perf_counter() - t0)
    return dict(n_envs=n_envs, steps=steps, seconds=best, compile_s=compile_s,
                env_steps_per_s=n_envs * steps / best)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n-envs", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--steps", type=int, default=100)
    a = p.parse_args()
    rows = [measure(n, a.steps) for n in a.n_envs]
    for r in rows:
        print(f"n_envs={r['n_envs']:5d}  {r['env_steps_per_s']:12,.0f} env-steps/s  "
              f"(best of 3: {r['seconds']:.3f} s, compile {r['compile_s']:.1f} s)")
    print(json.dumps(dict(device=str(jax.devices()[0]), rows=rows)))


if __name__ == "__main__":
    main()
