"""A pipelined preset's update on two devices against one, and against its unpipelined base.

    python -m benchmarks.pipeline_speedup [--preset general] [--base general_long_final]
        [--updates 5] [--rounds 4] [--out FILE]

Three compiled chunks of ``--updates`` updates, called in ``--rounds`` interleaved rounds in
this process (:func:`dpdjax.timing.interleaved`): the base preset (each update learns from its
own rollout), the pipelined preset on one device (the rollout and the learning one after the
other: the same algorithm) and on two XLA host devices (:mod:`dpdjax.stages`: side by side).
Prints the best seconds per update of each and the ratios; the pipelined chunk on one and on
two devices must give the same training metrics to float32 rounding (checked here too).
Run as its own process: it asks JAX for two host devices before JAX starts its backends.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax.errors import UsageError
from dpdjax.stages import make_chunk as make_staged_chunk
from dpdjax.sharding import replicate
from dpdjax.stages import request_cpu_devices, stage_mesh
from dpdjax.timing import interleaved
from dpdjax.train import init_runner, make_chunk, make_components


def measure(preset: str = "general", base: str = "general_long_final", updates: int = 5, rounds: int = 4) -> dict:
    """Best seconds per update of ``base``, of ``preset`` on one device and on two."""
    if jax.device_count() < 2:
        raise UsageError("pipeline_speedup: needs two devices; run it as its own process "
                         "(python -m benchmarks.pipeline_speedup) so it can ask for two host devices")
    cp, cb, hp = PRESETS[preset].config, PRESETS[base].config, PRESETS[preset].hparams
    if not cp.pipeline:
        raise UsageError(f"--preset: {preset} is not pipelined (TrainConfig.pipeline)")
    mesh = stage_mesh()
    rb = init_runner(make_components(cb), jax.random.PRNGKey(0), PRESETS[base].hparams)
    rp = init_runner(make_components(cp), jax.random.PRNGKey(0), hp)
    rs = replicate(rp, mesh)
    chunks = {base: (make_chunk(cb, updates).lower(rb, PRESETS[base].hparams).compile(), rb, PRESETS[base].hparams),
              f"{preset}, one device": (make_chunk(cp, updates).lower(rp, hp).compile(), rp, hp),
              f"{preset}, two devices": (make_staged_chunk(cp, updates, mesh).lower(rs, hp).compile(), rs, hp)}
    outs = {name: jax.block_until_ready(f(r, h)) for name, (f, r, h) in chunks.items()}  # warm-up and results
    times = interleaved({name: (lambda _, f=f, r=r, h=h: f(r, h)) for name, (f, r, h) in chunks.items()}, rounds)
    best = {name: min(w for w, _ in ts) / updates for name, ts in times.items()}
    one, two = (np.asarray(outs[f"{preset}, {d}"][1]["final_bound"]) for d in ("one device", "two devices"))
    names = list(chunks)
    return dict(preset=preset, base=base, updates=updates, rounds=rounds, n_envs=cp.n_envs,
                s_per_update=best, all_s_per_update={n: [w / updates for w, _ in ts] for n, ts in times.items()},
                two_devices_vs_base=best[names[0]] / best[names[2]],
                two_devices_vs_one_device=best[names[1]] / best[names[2]],
                final_bound_max_abs_diff_one_vs_two=float(np.max(np.abs(one - two))),
                devices=[str(d) for d in jax.devices()], cores=os.cpu_count(), loadavg=list(os.getloadavg()))


def main():
    p = OneLineParser(description=__doc__)
    p.add_argument("--preset", default="general", choices=sorted(k for k, v in PRESETS.items()
                                                                             if v.config.pipeline))
    p.add_argument("--base", default="general_long_final", choices=sorted(PRESETS))
    p.add_argument("--updates", type=ranged(int, 1), default=5)
    p.add_argument("--rounds", type=ranged(int, 1), default=4)
    p.add_argument("--out", default=None, help="write the result as JSON here")
    a = p.parse_args()
    request_cpu_devices()  # two host devices, before anything starts JAX's backends
    r = measure(a.preset, a.base, a.updates, a.rounds)
    for name, s in r["s_per_update"].items():
        print(f"{name:36s} {s * 1000:8.1f} ms per update (best of {r['rounds']} interleaved rounds)")
    print(f"two devices: {r['two_devices_vs_base']:.2f}x the base's speed, {r['two_devices_vs_one_device']:.2f}x "
          f"one device's; training metrics one vs two devices max |diff| {r['final_bound_max_abs_diff_one_vs_two']:.3g} m")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(r, f, indent=1)
    print(json.dumps(r))


if __name__ == "__main__":
    sys.exit(run_command(main))
