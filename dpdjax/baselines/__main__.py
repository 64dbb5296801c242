"""Run every geometry baseline on a world and compare on the true world (paper Fig. 7).

    python -m dpdjax.baselines --stations 3 --out DIR [--seed 0] [--world default|random]

Prints a table (method, bound on the true world, bound on the empirical model, stations in
low-SNR regions, wall time) and writes DIR/baselines.json and DIR/baselines.png.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Literal

import jax
import numpy as np
from dpdjax.cliutil import parse

from dpdjax.baselines import (bound_of, feasible_uniform, circle_geometry, optimize_ga, optimize_geometry, optimize_pso,
                              random_geometry)
from dpdjax.physics import World
from dpdjax.plotting import save_map


@dataclasses.dataclass(frozen=True)
class Args:
    """Geometry baselines on the paper's map."""

    out: str
    """output directory (created)"""
    stations: int = 3
    """number of stations L (>= 2)"""
    seed: int = 0
    """PRNG seed"""
    world: Literal["default", "random"] = "default"
    """the paper's default map, or a random map drawn from the seed"""
    n_starts: int = 64
    """random starts of the gradient baseline"""
    generations: int = 300
    """GA/PSO generations (population 128)"""


def run(args: Args) -> dict:
    if args.stations < 2:
        raise ValueError(f"stations: must be >= 2, got {args.stations}")
    key = jax.random.PRNGKey(args.seed)
    world = World.default() if args.world == "default" else World.random(jax.random.fold_in(key, 7))
    emp = world.empirical()
    L = args.stations
    methods = {
        "gradient (true world, oracle)": lambda k: optimize_geometry(world, k, n_stations=L, n_starts=args.n_starts),
        "gradient (empirical)": lambda k: optimize_geometry(emp, k, n_stations=L, n_starts=args.n_starts),
        "GA (empirical)": lambda k: optimize_ga(emp, k, n_stations=L, generations=args.generations),
        "PSO (empirical)": lambda k: optimize_pso(emp, k, n_stations=L, generations=args.generations),
        "circle rule": lambda k: circle_geometry(world, n_stations=L),
        "random (mean of 256)": lambda k: random_geometry(world, k, n_stations=L, n_samples=256),
    }
    rows = []
    for i, (name, fn) in enumerate(methods.items()):
        k = jax.random.fold_in(key, i)
        jax.block_until_ready(fn(k))  # compile
        t0 = time.perf_counter()
        res = jax.block_until_ready(fn(k))
        wall = time.perf_counter() - t0
        st = np.asarray(res.stations)
        if name.startswith("random"):  # the mean over the 256 samples, on both worlds
            samples = feasible_uniform(k, world, (256, L))
            true_b, emp_b = float(bound_of(world, samples).mean()), float(bound_of(emp, samples).mean())
        else:
            true_b, emp_b = float(bound_of(world, res.stations)), float(bound_of(emp, res.stations))
        in_low = np.asarray(world.in_low_snr(res.stations)).astype(int).tolist()
        rows.append(dict(method=name, bound_true_m=true_b, bound_empirical_m=emp_b,
                         stations_in_low_snr=int(sum(in_low)), in_low_snr=in_low,
                         noise_rise_db=np.asarray(world.noise_db(res.stations)).round(2).tolist(),
                         stations_m=st.round(1).tolist(), wall_s=wall))
    return dict(config=dataclasses.asdict(args), device=str(jax.devices()[0]), rows=rows)


def main(argv=None) -> int:
    try:
        args = parse(Args, argv)
    except SystemExit as e:
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        os.makedirs(args.out, exist_ok=True)
        result = run(args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    header = f"{'method':32s} {'bound true (m)':>15s} {'bound emp. (m)':>15s} {'in low-SNR':>10s} {'wall (s)':>9s}"
    print(header)
    print("-" * len(header))
    for r in result["rows"]:
        print(f"{r['method']:32s} {r['bound_true_m']:15.3f} {r['bound_empirical_m']:15.3f} "
              f"{r['stations_in_low_snr']:10d} {r['wall_s']:9.2f}")
    with open(os.path.join(args.out, "baselines.json"), "w") as f:
        json.dump(result, f, indent=2)
    world = World.default() if args.world == "default" else World.random(jax.random.fold_in(jax.random.PRNGKey(args.seed), 7))
    geoms = {r["method"]: np.asarray(r["stations_m"]) for r in result["rows"] if not r["method"].startswith("random")}
    save_map(os.path.join(args.out, "baselines.png"), world, geometries=geoms,
             title=f"Geometry baselines, L = {args.stations}")
    print(f"wrote {args.out}/baselines.json and baselines.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
