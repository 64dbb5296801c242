"""Training throughput of the paper preset: env-steps per second of the full update
(rollout plus the VDN/IB actor-critic update), and the trainer's compile time.

    python -m benchmarks.train_throughput [--updates 5]
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from dpdjax.train import PRESETS, HParams, init_runner, make_chunk, make_learner


def measure(preset: str = "paper", updates: int = 5) -> dict:
    config = PRESETS[preset]
    hp = HParams()
    runner = init_runner(make_learner(config), jax.random.PRNGKey(0), hp)
    chunk = make_chunk(config, updates)
    t0 = time.perf_counter()
    lowered = chunk.lower(runner, hp)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    runner, m = compiled(runner, hp)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    runner, m = compiled(runner, hp)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    steps = updates * config.env_steps_per_update
    return dict(preset=preset, updates=updates, n_envs=config.n_envs, t_max=config.env.t_max,
                seconds=dt, compile_s=compile_s, env_steps_per_s=steps / dt, device=str(jax.devices()[0]))


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="paper")
    p.add_argument("--updates", type=int, default=5)
    a = p.parse_args()
    r = measure(a.preset, a.updates)
    print(f"{r['preset']}: {r['env_steps_per_s']:,.0f} env-steps/s (rollout + update), "
          f"{r['updates']} updates in {r['seconds']:.1f} s, compile {r['compile_s']:.1f} s")
    print(json.dumps(r))


if __name__ == "__main__":
    main()
