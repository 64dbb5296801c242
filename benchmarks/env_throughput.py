"""Random-policy environment throughput (reward included), env-steps per second.

    python -m benchmarks.env_throughput [--n-envs 1024 4096] [--steps 100]

One env-step = one step of one episode (all L stations move, sense, observe, the central
station refines its DPD estimate, and the reward is computed): :func:`dpdjax.env.random_rollout`,
which consumes the observations so that XLA cannot drop them as dead code.
"""

from __future__ import annotations

import sys
import functools
import json
import time

import jax

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.env import EnvConfig, LocationEnv, random_rollout
from dpdjax.timing import best_of


def rollout_program(n_envs: int, steps: int):
    """The jitted ``key -> mean reward per step [steps]`` of ``n_envs`` random-policy episodes of
    ``steps`` steps on the default map."""
    env = LocationEnv(EnvConfig(t_max=steps))
    return jax.jit(functools.partial(random_rollout, env, env.default_params(), n_envs=n_envs, steps=steps))


def measure(n_envs: int, steps: int = 100, repeats: int = 3) -> dict:
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    f = rollout_program(n_envs, steps).lower(key).compile()
    compile_s = time.perf_counter() - t0
    best, cpu = best_of(f, key, repeats=repeats)
    return dict(n_envs=n_envs, steps=steps, seconds=best, cpu_seconds=cpu, compile_s=compile_s,
                env_steps_per_s=n_envs * steps / best)


def main():
    p = OneLineParser(description=__doc__)
    p.add_argument("--n-envs", type=ranged(int, 1), nargs="+", default=[1024, 4096])
    p.add_argument("--steps", type=ranged(int, 1), default=100)
    a = p.parse_args()
    rows = [measure(n, a.steps) for n in a.n_envs]
    for r in rows:
        print(f"n_envs={r['n_envs']:5d}  {r['env_steps_per_s']:12,.0f} env-steps/s  "
              f"(best of 3: {r['seconds']:.3f} s, compile {r['compile_s']:.1f} s)")
    print(json.dumps(dict(device=str(jax.devices()[0]), rows=rows)))


if __name__ == "__main__":
    sys.exit(run_command(main))
