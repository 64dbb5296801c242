"""A preset's training update compiled two ways, both timed in interleaved rounds in one process.

    python -m benchmarks.update_variants --compare {tracker_sums,threefry} [--preset general_long_final]
        [--updates 5] [--rounds 4] [--out FILE]

Comparisons (each pair computes the same model; only how XLA:CPU runs it differs):

* ``tracker_sums``: the tracker's six Horner sums recomputed per derivative entry by XLA's
  fusion (``dpdjax.estimator._STORE_SUMS = False``, the former program) against stored once
  (``dpdjax.estimator._stored``); ``python -m benchmarks.tracker_sums`` runs this one.
* ``threefry``: JAX's Threefry hash (every ``jax.random`` call: key splits, the actors'
  categorical draws, the noise estimate's gamma draws) lowered on CPU as JAX's rolled loop of
  five iterations against written out (``dpdjax.rng.set_threefry_lowering``, what
  ``import dpdjax`` does with ``DPDJAX_UNROLLED_THREEFRY=1``): the same random bits.

Both programs of the preset's compiled chunk of ``--updates`` updates are built in this process
(each switch is read when a program is traced and lowered) and called in ``--rounds``
interleaved rounds (:func:`dpdjax.timing.interleaved`); prints the best seconds per update of
each, the ratio, and whether the two give the same training metrics and parameters after the
chunk.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from typing import Callable, Dict, Iterator, Tuple

import jax
import numpy as np

from dpdjax import estimator, rng
from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax.runio import params_digest
from dpdjax.timing import interleaved
from dpdjax.train import init_runner, make_chunk, make_components


@contextlib.contextmanager
def _store_sums(store: bool) -> Iterator[None]:
    saved = estimator._STORE_SUMS
    estimator._STORE_SUMS = store
    try:
        yield
    finally:
        estimator._STORE_SUMS = saved


@contextlib.contextmanager
def _threefry(unrolled: bool) -> Iterator[None]:
    saved = rng.threefry_unrolled()
    if not rng.set_threefry_lowering(unrolled):
        raise RuntimeError("this JAX does not expose its Threefry lowerings where dpdjax.rng expects them")
    try:
        yield
    finally:
        rng.set_threefry_lowering(saved)


COMPARISONS: Dict[str, Tuple[Tuple[str, Callable[[], contextlib.AbstractContextManager]], ...]] = {
    "tracker_sums": (("recomputed", lambda: _store_sums(False)), ("stored", lambda: _store_sums(True))),
    "threefry": (("rolled", lambda: _threefry(False)), ("unrolled", lambda: _threefry(True))),
}


def measure(compare: str, preset: str = "general_long_final", updates: int = 5, rounds: int = 4) -> dict:
    """Best seconds per update of the two programs of ``COMPARISONS[compare]`` (the first is the
    baseline: ``speedup`` = its time over the second's)."""
    config, hp = PRESETS[preset].config, PRESETS[preset].hparams
    runner = init_runner(make_components(config), jax.random.PRNGKey(0), hp)
    calls, outs = {}, {}
    for name, variant in COMPARISONS[compare]:
        with variant():
            chunk = make_chunk(config, updates).lower(runner, hp).compile()
        calls[name] = lambda chunk=chunk: jax.block_until_ready(chunk(runner, hp))
        outs[name] = calls[name]()  # warm-up, and the results compared below
    times = interleaved({name: (lambda r, call=call: call()) for name, call in calls.items()}, rounds)
    best = {name: min(wall for wall, _ in ts) for name, ts in times.items()}
    (base, _), (new, _) = COMPARISONS[compare]
    metrics = {name: np.asarray(out[1]["final_bound"]) for name, out in outs.items()}
    return dict(compare=compare, preset=preset, updates=updates, rounds=rounds, n_envs=config.n_envs,
                s_per_update={name: b / updates for name, b in best.items()},
                all_s_per_update={name: [wall / updates for wall, _ in ts] for name, ts in times.items()},
                speedup=best[base] / best[new],
                final_bound_max_abs_diff=float(np.max(np.abs(metrics[new] - metrics[base]))),
                same_params=params_digest(jax.device_get(outs[new][0].params))
                == params_digest(jax.device_get(outs[base][0].params)),
                device=str(jax.devices()[0]), loadavg=list(os.getloadavg()))


def report(r: dict, out: str | None) -> None:
    for name, s in r["s_per_update"].items():
        print(f"{name:10s} {s * 1000:8.1f} ms per update (best of {r['rounds']} interleaved rounds)")
    print(f"speed-up {r['speedup']:.2f}x; training metrics max |diff| {r['final_bound_max_abs_diff']:.3g} m; "
          f"same parameters: {r['same_params']}")
    if out:
        with open(out, "w") as f:
            json.dump(r, f, indent=1)
    print(json.dumps(r))


def add_arguments(p, presets) -> None:
    p.add_argument("--preset", default="general_long_final", choices=sorted(presets))
    p.add_argument("--updates", type=ranged(int, 1), default=5)
    p.add_argument("--rounds", type=ranged(int, 1), default=4)
    p.add_argument("--out", default=None, help="write the result as JSON here")


def main():
    p = OneLineParser(description=__doc__)
    p.add_argument("--compare", required=True, choices=sorted(COMPARISONS))
    add_arguments(p, PRESETS)
    a = p.parse_args()
    report(measure(a.compare, a.preset, a.updates, a.rounds), a.out)


if __name__ == "__main__":
    sys.exit(run_command(main))
