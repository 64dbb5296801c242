"""Speed-up from splitting episodes over devices (jax.sharding), measured side by side.

    python -m benchmarks.sharding_speedup [--devices 1 2] [--updates 2] [--preset paper]

Each device count runs in its own process (``XLA_FLAGS=--xla_force_host_platform_device_count=N``
must be set before JAX starts), one after the other on the same machine: the update of the
paper preset (or ``--preset``; rollout plus VDN/IB update) in env-steps/s after compilation
(``benchmarks.train_throughput.measure``), and the ratio to one device. On a CPU host the devices are threads of the same cores, so this measures how well
XLA keeps the cores busy with N independent shards; on GPUs it measures the scale-out.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.runio import atomic_write_json

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The child measures with benchmarks.train_throughput (run from the repository root).
CHILD = """
import json, sys
from benchmarks.train_throughput import measure
print(json.dumps(measure(sys.argv[3], int(sys.argv[2]), n_devices=int(sys.argv[1]))))
"""


def measure(n_devices: int, updates: int, preset: str = "paper") -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}")
    out = subprocess.run([sys.executable, "-c", CHILD, str(n_devices), str(updates), preset], env=env, check=True,
                         capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    p = OneLineParser(description=__doc__)
    p.add_argument("--devices", type=ranged(int, 1), nargs="+", default=[1, 2])
    p.add_argument("--updates", type=ranged(int, 1), default=2)
    p.add_argument("--preset", default="paper", help="training preset (dpdjax.config.PRESETS)")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    a = p.parse_args()
    rows = [measure(n, a.updates, a.preset) for n in a.devices]
    base = rows[0]["env_steps_per_s"]
    for r in rows:
        r["speedup"] = r["env_steps_per_s"] / base
        print(f"{r['devices']} device(s): {r['env_steps_per_s']:,.0f} env-steps/s, x{r['speedup']:.2f} "
              f"(compile {r['compile_s']:.1f} s)")
    result = dict(date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), cores=os.cpu_count(),
                  loadavg=os.getloadavg(), rows=rows)
    print(json.dumps(result))
    if a.out:
        atomic_write_json(a.out, result)


if __name__ == "__main__":
    sys.exit(run_command(main))
