"""The ``baselines`` command: every geometry baseline on a world, compared on the true world
(paper Fig. 7).

    python -m dpdjax.baselines --stations 3 --out DIR [--seed 0] [--world default|random]
    dpdjax baselines ...

Prints a table (method, bound on the true world, bound on the empirical model, stations in
low-SNR regions, wall time) and writes DIR/baselines.json and DIR/baselines.png.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Literal

import jax
import numpy as np

from dpdjax.baselines.common import bound_of, feasible_positions
from dpdjax.baselines.evolution import optimize_ga, optimize_pso
from dpdjax.baselines.gradient import optimize_geometry
from dpdjax.baselines.static import circle_geometry, random_geometry
from dpdjax.cliutil import INT32_SEED, check_ranges, one_line_errors, parse_flags
from dpdjax.physics import World
from dpdjax.plotting import save_map
from dpdjax.runio import atomic_write_json
from dpdjax.signals import interruptible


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
    """random starts of the gradient baseline (>= 1)"""
    generations: int = 300
    """GA/PSO generations (population 128; >= 1)"""


RANGES = {"stations": (2, None), "seed": INT32_SEED, "n_starts": (1, None), "generations": (1, None)}


def make_world(args: Args) -> World:
    """The default map, or a random map drawn from the seed."""
    key = jax.random.PRNGKey(args.seed)
    return World.default() if args.world == "default" else World.random(jax.random.fold_in(key, 7))


def run(args: Args) -> dict:
    """Run the baselines; returns the rows written to baselines.json."""
    check_ranges(args, RANGES)
    key = jax.random.PRNGKey(args.seed)
    world = make_world(args)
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
            samples = feasible_positions(k, world, (256, L))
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
    """``python -m dpdjax.baselines``: returns the exit status."""
    args, status = parse_flags(Args, argv)
    if args is None:
        return status
    with interruptible(), one_line_errors() as status:
        check_ranges(args, RANGES)
        os.makedirs(args.out, exist_ok=True)
        result = run(args)
        header = f"{'method':32s} {'bound true (m)':>15s} {'bound emp. (m)':>15s} {'in low-SNR':>10s} {'wall (s)':>9s}"
        print(header)
        print("-" * len(header))
        for r in result["rows"]:
            print(f"{r['method']:32s} {r['bound_true_m']:15.3f} {r['bound_empirical_m']:15.3f} "
                  f"{r['stations_in_low_snr']:10d} {r['wall_s']:9.2f}")
        atomic_write_json(os.path.join(args.out, "baselines.json"), result)
        geoms = {r["method"]: np.asarray(r["stations_m"]) for r in result["rows"] if not r["method"].startswith("random")}
        save_map(os.path.join(args.out, "baselines.png"), make_world(args), geometries=geoms,
                 title=f"Geometry baselines, L = {args.stations}")
        print(f"wrote {args.out}/baselines.json and baselines.png")
        return 0
    return status.code
