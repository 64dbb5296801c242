"""The tracker's Horner sums stored once against recomputed per derivative entry, in one process.

    python -m benchmarks.tracker_sums [--preset general_long_final] [--updates 5] [--rounds 4] [--out FILE]

``dpdjax.estimator._stored`` makes XLA compute the six Horner sums of the environment's
Newton step once per step; without it (``estimator._STORE_SUMS = False``, the former program)
XLA's CPU backend evaluates them once per entry of the Hessian and the gradient and for the
cost. ``python -m benchmarks.update_variants --compare tracker_sums`` with the presets whose
tracker has Horner sums: both programs of the preset's compiled chunk of ``--updates`` updates
are built in this process and called in ``--rounds`` interleaved rounds; prints the best
seconds per update of each and the ratio, and whether the two give the same training metrics
and parameters after the chunk.
"""

from __future__ import annotations

import sys

from benchmarks.update_variants import add_arguments, measure as measure_variants, report
from dpdjax.cliutil import OneLineParser, run_command
from dpdjax.config import PRESETS


def measure(preset: str = "general_long_final", updates: int = 5, rounds: int = 4) -> dict:
    return measure_variants("tracker_sums", preset, updates, rounds)


def main():
    p = OneLineParser(description=__doc__)
    add_arguments(p, [n for n, q in PRESETS.items() if q.config.env.tracker_derivatives == "horner"])
    a = p.parse_args()
    report(measure(a.preset, a.updates, a.rounds), a.out)


if __name__ == "__main__":
    sys.exit(run_command(main))
