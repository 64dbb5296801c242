"""The tracker's Horner sums stored once against recomputed per derivative entry, in one process.

    python -m benchmarks.tracker_sums [--preset general] [--updates 5] [--rounds 4] [--out FILE]

``dpdjax.estimator._stored`` makes XLA compute the six Horner sums of the environment's
Newton step once per step; without it (``estimator._STORE_SUMS = False``, the former program)
XLA's CPU backend evaluates them once per entry of the Hessian and the gradient and for the
cost. Both programs of the preset's compiled chunk of ``--updates`` updates are built in this
process (the switch is read when a program is traced) and called in ``--rounds`` interleaved
rounds (:func:`dpdjax.timing.interleaved`); prints the best seconds per update of each and the
ratio, and whether the two give the same training metrics and parameters after the chunk.
"""

from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np

from dpdjax import estimator
from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax.runio import params_digest
from dpdjax.timing import interleaved
from dpdjax.train import init_runner, make_chunk, make_components


def measure(preset: str = "general", updates: int = 5, rounds: int = 4) -> dict:
    config, hp = PRESETS[preset].config, PRESETS[preset].hparams
    runner = init_runner(make_components(config), jax.random.PRNGKey(0), hp)
    calls, outs = {}, {}
    saved = estimator._STORE_SUMS
    try:
        for name, store in (("recomputed", False), ("stored", True)):
            estimator._STORE_SUMS = store
            chunk = make_chunk(config, updates).lower(runner, hp).compile()
            calls[name] = lambda chunk=chunk: jax.block_until_ready(chunk(runner, hp))
            outs[name] = calls[name]()  # warm-up, and the results compared below
    finally:
        estimator._STORE_SUMS = saved
    times = interleaved({name: (lambda r, call=call: call()) for name, call in calls.items()}, rounds)
    best = {name: min(wall for wall, _ in ts) for name, ts in times.items()}
    metrics = {name: np.asarray(out[1]["final_bound"]) for name, out in outs.items()}
    return dict(preset=preset, updates=updates, rounds=rounds, n_envs=config.n_envs,
                s_per_update={name: b / updates for name, b in best.items()},
                all_s_per_update={name: [wall / updates for wall, _ in ts] for name, ts in times.items()},
                speedup=best["recomputed"] / best["stored"],
                final_bound_max_abs_diff=float(np.max(np.abs(metrics["stored"] - metrics["recomputed"]))),
                same_params=params_digest(jax.device_get(outs["stored"][0].params))
                == params_digest(jax.device_get(outs["recomputed"][0].params)),
                device=str(jax.devices()[0]), loadavg=list(os.getloadavg()))


def main():
    p = OneLineParser(description=__doc__)
    p.add_argument("--preset", default="general", choices=sorted(n for n, q in PRESETS.items()
                                                                 if q.config.env.tracker_derivatives == "horner"))
    p.add_argument("--updates", type=ranged(int, 1), default=5)
    p.add_argument("--rounds", type=ranged(int, 1), default=4)
    p.add_argument("--out", default=None, help="write the result as JSON here")
    a = p.parse_args()
    r = measure(a.preset, a.updates, a.rounds)
    for name, s in r["s_per_update"].items():
        print(f"{name:10s} {s * 1000:8.1f} ms per update (best of {a.rounds} interleaved rounds)")
    print(f"speed-up {r['speedup']:.2f}x; training metrics max |diff| {r['final_bound_max_abs_diff']:.3g} m; "
          f"same parameters: {r['same_params']}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(r, f, indent=1)
    print(json.dumps(r))


if __name__ == "__main__":
    sys.exit(run_command(main))
