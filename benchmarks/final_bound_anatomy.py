"""What a trained policy's greedy final bound is made of: ``paper_fast`` (or a variant of its
shaping) trained for ``--updates`` updates from one seed, then rolled out greedily on the 256
fixed evaluation starts (:func:`dpdjax.evaluation.evaluate`).

    python -m benchmarks.final_bound_anatomy --seed 0 --shaping exact --out OUT.json

Writes the per-step mean bound over the episodes (m, [t_max]), the fraction of episodes with two
stations closer than ``CLUMP_M`` (sharing a gap of the ring) at every step, quantiles of the
final bounds, and the mean final bound of the episodes that share and of those that do not.
The drift of the last steps is ``step_mean_bound_m[-1] - min(step_mean_bound_m)``. Quality
only (no timing): it can run beside other jobs.
"""

from __future__ import annotations

import dataclasses
import datetime
import sys

import jax
import numpy as np

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS, SHAPINGS
from dpdjax.evaluation import clumped, evaluate
from dpdjax.runio import atomic_write_json
from dpdjax.train import init_runner, make_chunk, make_components

QUANTILES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)


def anatomy(seed: int, updates: int, shaping: str) -> dict:
    preset = PRESETS["paper_fast"]
    config = dataclasses.replace(preset.config, n_updates=updates, shaping=shaping)
    hp = preset.hparams
    runner = init_runner(make_components(config), jax.random.PRNGKey(seed), hp)
    chunk = make_chunk(config, 10)
    for _ in range(updates // 10):
        runner, _ = chunk(runner, hp)
    greedy, _ = evaluate(config, runner.policy)
    bounds = np.asarray(greedy.bounds)  # [T, N] m
    stations = np.asarray(greedy.stations)  # [T, N, L, 2] m
    sharing = clumped(stations)  # [T, N]
    final, share = bounds[-1], sharing[-1]
    return dict(seed=seed, updates=updates, shaping=shaping, episodes=int(final.shape[0]),
                final_bound_m=float(final.mean()),
                final_quantiles_m={str(q): float(np.quantile(final, q)) for q in QUANTILES},
                sharing_fraction=float(share.mean()),
                final_bound_sharing_m=float(final[share].mean()) if share.any() else None,
                final_bound_not_sharing_m=float(final[~share].mean()) if (~share).any() else None,
                step_mean_bound_m=[float(b) for b in bounds.mean(1)],
                step_sharing_fraction=[float(f) for f in sharing.mean(1)])


def main(argv=None) -> int:
    p = OneLineParser(prog="python -m benchmarks.final_bound_anatomy", description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=ranged(int, 0), default=0)
    p.add_argument("--updates", type=ranged(int, 10), default=PRESETS["paper_fast"].config.n_updates,
                   help="training updates (a multiple of 10)")
    p.add_argument("--shaping", choices=SHAPINGS, default=PRESETS["paper_fast"].config.shaping)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if a.updates % 10:
        p.error(f"--updates: must be a multiple of 10, got {a.updates}")
    result = anatomy(a.seed, a.updates, a.shaping)
    result["date"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    atomic_write_json(a.out, result)
    s = result["step_mean_bound_m"]
    print(f"seed {a.seed} {a.shaping}: final {result['final_bound_m']:.4f} m, sharing {result['sharing_fraction']:.3f} "
          f"(sharing {result['final_bound_sharing_m']}, not {result['final_bound_not_sharing_m']}), "
          f"drift {s[-1] - min(s):.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
