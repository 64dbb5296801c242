"""Speed-up from splitting episodes over devices (jax.sharding), measured side by side.

    python -m benchmarks.sharding_speedup [--devices 1 2] [--updates 2]

Each device count runs in its own process (``XLA_FLAGS=--xla_force_host_platform_device_count=N``
must be set before JAX starts), one after the other on the same machine: the paper preset's
update (rollout plus VDN/IB update) in env-steps/s after compilation, and the ratio to one
device. On a CPU host the devices are threads of the same cores, so this measures how well
XLA keeps the cores busy with N independent shards; on GPUs it measures the scale-out.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

CHILD = """
import json, sys, time
import jax
from dpdjax.sharding import episode_mesh, replicate
from dpdjax.train import PRESETS, HParams, init_runner, make_chunk, make_learner
n, updates = int(sys.argv[1]), int(sys.argv[2])
config = PRESETS["paper"]
mesh = episode_mesh(n) if n > 1 else None
hp = HParams()
runner = replicate(init_runner(make_learner(config, mesh), jax.random.PRNGKey(0), hp), mesh)
t0 = time.perf_counter()
chunk = make_chunk(config, updates, mesh).lower(runner, hp).compile()
compile_s = time.perf_counter() - t0
runner, m = chunk(runner, hp); jax.block_until_ready(m)
t0 = time.perf_counter()
runner, m = chunk(runner, hp); jax.block_until_ready(m)
dt = time.perf_counter() - t0
print(json.dumps(dict(devices=n, seconds=dt, compile_s=compile_s,
                      env_steps_per_s=updates * config.env_steps_per_update / dt)))
"""


def measure(n_devices: int, updates: int) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}")
    out = subprocess.run([sys.executable, "-c", CHILD, str(n_devices), str(updates)], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    p.add_argument("--updates", type=int, default=2)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    a = p.parse_args()
    rows = [measure(n, a.updates) for n in a.devices]
    base = rows[0]["env_steps_per_s"]
    for r in rows:
        r["speedup"] = r["env_steps_per_s"] / base
        print(f"{r['devices']} device(s): {r['env_steps_per_s']:,.0f} env-steps/s, x{r['speedup']:.2f} "
              f"(compile {r['compile_s']:.1f} s)")
    result = dict(date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), cores=os.cpu_count(),
                  loadavg=os.getloadavg(), rows=rows)
    print(json.dumps(result))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
