"""Do trained stations spread over the ring's gaps, or share one? Final bound per run, split by
whether two stations end within ``CLUMP_M`` (500 m) of each other.

    python -m experiments.gap_sharing --out DIR RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a ``python -m dpdjax.train`` output. Its greedy policy runs from the CLI's
fixed evaluation starts (:func:`dpdjax.evaluation.evaluate`, the same episodes as its summary.json);
for every episode the smallest distance between two stations at the final step decides
"shared" (< 500 m: two stations on one spot, e.g. in one gap of the default map's 1 km ring)
or "spread". On the default map the optimum (the gradient oracle) puts one station in each of
the three gaps; a shared gap costs about 5% of bound.

Writes DIR/gap_sharing.json and DIR/gap_sharing.md (one row per run).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from dpdjax.cliutil import OneLineParser, run_command
from dpdjax.evaluation import CLUMP_M, evaluate, min_separation
from dpdjax.runio import atomic_write_json, atomic_write_text, read_run

NAME = "gap_sharing"


def run_row(directory: str) -> dict:
    """Evaluate one run directory: bounds and shared-position statistics over its starts."""
    run = read_run(directory)
    config = run.config
    greedy, _ = evaluate(config, run.runner.policy)
    b = np.asarray(greedy.bounds[-1], np.float64)  # [N] m
    sep = min_separation(np.asarray(greedy.stations[-1], np.float64))  # [N] m
    shared = sep < CLUMP_M
    return dict(run=str(directory), seed=run.seed, comm=run.comm, episodes=int(b.size),
                final_bound_m=float(b.mean()), shared_fraction=float(shared.mean()),
                bound_shared_m=float(b[shared].mean()) if shared.any() else None,
                bound_spread_m=float(b[~shared].mean()) if (~shared).any() else None,
                min_separation_median_m=float(np.median(sep)),
                vice_ids=bool(config.vice_ids), distances=list(config.env.distances))


def markdown(rows) -> str:
    fmt = lambda x: "" if x is None else f"{x:.3f}"
    lines = [f"| run | messages | seed | final bound (m) | episodes with two stations within {CLUMP_M:.0f} m | "
             "bound, shared (m) | bound, spread (m) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['run']} | {'yes' if r['comm'] else 'no'} | {r['seed']} | {r['final_bound_m']:.3f} | "
                     f"{r['shared_fraction']:.3f} | {fmt(r['bound_shared_m'])} | {fmt(r['bound_spread_m'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("runs", nargs="+", help="training run directories")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = [run_row(d) for d in args.runs]
    result = dict(clump_m=CLUMP_M, rows=rows, wall_s=time.perf_counter() - t0)
    atomic_write_json(out / f"{NAME}.json", result)
    md = markdown(rows)
    atomic_write_text(out / f"{NAME}.md", md)
    print(md)
    print(f"wrote {out / (NAME + '.json')} and {NAME}.md ({result['wall_s']:.1f} s)")
    return result


if __name__ == "__main__":
    sys.exit(run_command(main))
