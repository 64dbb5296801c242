"""Do trained stations spread over the ring's gaps, or share one? Final bound per run, split by
whether two stations end within ``CLUMP_M`` (500 m) of each other.

    python experiments/gap_sharing.py --out DIR RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a ``python -m dpdjax.train`` output. Its greedy policy runs from the CLI's
fixed evaluation starts (``dpdjax.train.evaluate``, the same episodes as its summary.json);
for every episode the smallest distance between two stations at the final step decides
"shared" (< 500 m: two stations on one spot, e.g. in one gap of the default map's 1 km ring)
or "spread". On the default map the optimum (the gradient oracle) puts one station in each of
the three gaps; a shared gap costs about 5% of bound.

Writes DIR/gap_sharing.json and DIR/gap_sharing.md (one row per run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `experiments` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from dpdjax.cli import CLUMP_M, load_run, min_separation
from dpdjax.train import evaluate

NAME = "gap_sharing"


def run_row(directory: str) -> dict:
    """Evaluate one run directory: bounds and shared-position statistics over its starts."""
    config, runner, meta = load_run(directory)
    greedy, _ = evaluate(config, runner.params)
    b = np.asarray(greedy.bounds[-1], np.float64)  # [N] m
    sep = min_separation(np.asarray(greedy.stations[-1], np.float64))  # [N] m
    shared = sep < CLUMP_M
    return dict(run=str(directory), seed=int(meta["seed"]), comm=bool(meta["comm"]), episodes=int(b.size),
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
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("runs", nargs="+", help="training run directories")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = [run_row(d) for d in args.runs]
    result = dict(clump_m=CLUMP_M, rows=rows, wall_s=time.perf_counter() - t0)
    (out / f"{NAME}.json").write_text(json.dumps(result, indent=2))
    md = markdown(rows)
    (out / f"{NAME}.md").write_text(md)
    print(md)
    print(f"wrote {out / (NAME + '.json')} and {NAME}.md ({result['wall_s']:.1f} s)")
    return result


if __name__ == "__main__":
    main()
