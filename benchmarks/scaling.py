"""Scaling of the environment and the trainer with episodes and stations, and peak memory.

    python -m benchmarks.scaling [--envs 256 1024 4096 16384] [--stations 3 5 8 16]
        [--stations-envs 1024] [--train-updates 1] [--no-train] [--out benchmarks/scaling]

Every configuration is the ``paper`` preset's (its ``EnvConfig`` and ``TrainConfig``: t_max 100,
4 move distances, 2 epochs x 2 minibatches, hidden 64) with only ``n_envs`` and / or
``n_stations`` changed, and runs in a fresh Python process of its own, so that its peak
resident memory (``ru_maxrss`` of that process: compile, buffers and all) is its own:

* environment: the jitted random-policy rollout of ``n_envs`` episodes x 100 steps
  (:func:`dpdjax.env.random_rollout`: observations, estimate and reward consumed), compiled
  ahead, then the best of 3 calls after a warm-up; env-steps/s = n_envs x 100 / seconds;
* training: :func:`dpdjax.train.make_chunk` of ``--train-updates`` updates (rollout plus the
  VDN / IB actor-critic update), compiled ahead, then one timed call (no warm-up: at 16,384
  episodes one update takes minutes); env-steps/s = updates x n_envs x 100 / seconds.

Episodes are scaled at 3 stations, stations at ``--stations-envs`` episodes. ``--paper-run``
also trains the ``paper`` preset in full through its command line (``python -m dpdjax.train
--preset paper``: compile, 300 updates, checkpoints, evaluation) and reports that process's
peak RSS and wall time. Writes
OUT.json (every row with its compile time and peak RSS, and the machine) and OUT.md (the two
tables). Time it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

from dpdjax.cliutil import OneLineParser, ranged

T_MAX = 100


def _config(n_envs: int, n_stations: int):
    from dpdjax.config import PRESETS

    p = PRESETS["paper"]
    env = dataclasses.replace(p.config.env, n_stations=n_stations)
    return dataclasses.replace(p.config, env=env, n_envs=n_envs), p.hparams


def measure_env(n_envs: int, n_stations: int) -> Dict:
    """One environment row, in this process (see the module docstring)."""
    import jax

    from dpdjax.env import LocationEnv, random_rollout
    from dpdjax.timing import best_of

    config, _ = _config(n_envs, n_stations)
    env = LocationEnv(config.env)
    fn = jax.jit(functools.partial(random_rollout, env, env.default_params(), n_envs=n_envs, steps=T_MAX))
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    compiled = fn.lower(key).compile()
    compile_s = time.perf_counter() - t0
    wall, cpu = best_of(compiled, key, repeats=3)
    return dict(kind="env", n_envs=n_envs, n_stations=n_stations, t_max=T_MAX, seconds=wall, cpu_seconds=cpu,
                compile_s=compile_s, env_steps_per_s=n_envs * T_MAX / wall)


def measure_train(n_envs: int, n_stations: int, updates: int) -> Dict:
    """One training row, in this process (see the module docstring)."""
    import jax

    from dpdjax.train import init_runner, make_chunk, make_components

    config, hp = _config(n_envs, n_stations)
    runner = init_runner(make_components(config), jax.random.PRNGKey(0), hp)
    t0 = time.perf_counter()
    compiled = make_chunk(config, updates).lower(runner, hp).compile()
    compile_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(compiled(runner, hp))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return dict(kind="train", n_envs=n_envs, n_stations=n_stations, t_max=T_MAX, updates=updates, seconds=wall,
                cpu_seconds=cpu, compile_s=compile_s, env_steps_per_s=updates * config.env_steps_per_update / wall)


def _child(kind: str, n_envs: int, n_stations: int, updates: int) -> Dict:
    """Run one row in a fresh interpreter; its peak RSS comes back with it."""
    cmd = [sys.executable, "-m", "benchmarks.scaling", "--one", kind, str(n_envs), str(n_stations), str(updates)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode == -9:  # SIGKILL: on this machine, the kernel's out-of-memory killer
        return dict(kind=kind, n_envs=n_envs, n_stations=n_stations, t_max=T_MAX, failed="killed (SIGKILL: out of memory)",
                    env_steps_per_s=None, seconds=None, compile_s=None, peak_rss_gib=None)
    if out.returncode != 0:
        raise RuntimeError(f"{kind} n_envs={n_envs} n_stations={n_stations} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def paper_run() -> Dict:
    """Train the paper preset in full in a child process: its peak RSS and wall seconds."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dpdjax.train", "--preset", "paper", "--out", tmp, "--no-progress"],
                       check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2 ** 20  # run first: the only child so far
    print(f"paper preset, full run: {wall:.0f} s, peak RSS {peak:.2f} GiB, final bound "
          f"{summary.get('final_bound_m', float('nan')):.3f} m", flush=True)
    return dict(wall_s=wall, peak_rss_gib=peak, final_bound_m=summary.get("final_bound_m"),
                train_wall_s=summary.get("wall_time_s"))


def _one(kind: str, n_envs: int, n_stations: int, updates: int) -> None:
    row = measure_env(n_envs, n_stations) if kind == "env" else measure_train(n_envs, n_stations, updates)
    row["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # KiB on Linux
    print(json.dumps(row))


def machine() -> Dict:
    import jax

    return dict(cpu=_cpu_name(), cores=os.cpu_count(), python=platform.python_version(), jax=jax.__version__,
                device=str(jax.devices()[0]), xla_flags=os.environ.get("XLA_FLAGS", ""),
                loadavg=list(os.getloadavg()), date=time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def table(rows: List[Dict], by: str) -> str:
    head = f"| {by} | env-steps/s | seconds | compile s | peak RSS GiB |\n|---:|---:|---:|---:|---:|\n"
    return head + "".join(f"| {r[by]:,} | {r['failed']} | | | |\n" if r.get("failed") else
                          f"| {r[by]:,} | {r['env_steps_per_s']:,.0f} | {r['seconds']:.2f} | {r['compile_s']:.1f} | "
                          f"{r['peak_rss_gib']:.2f} |\n" for r in rows)


def markdown(result: Dict) -> str:
    m = result["machine"]
    parts = [f"# Scaling (paper preset, t_max {T_MAX})\n\nMachine: {m['cpu']}, {m['cores']} cores, {m['device']}, "
             f"JAX {m['jax']}; load average at the start {m['loadavg'][0]:.2f}; finished {m['date']}. Each row is a fresh "
             "process; peak RSS is that process's.\n"]
    for kind, label in (("env", "Environment (random policy, 100-step rollout, best of 3)"),
                        ("train", f"Training (rollout + update, {result['train_updates']} update(s), one timed call)")):
        rows = [r for r in result["rows"] if r["kind"] == kind]
        if not rows:
            continue
        by_envs = [r for r in rows if r["n_stations"] == 3 and r["group"] == "envs"]
        by_st = [r for r in rows if r["group"] == "stations"]
        parts.append(f"\n## {label}\n\nEpisodes, 3 stations:\n\n{table(by_envs, 'n_envs')}")
        parts.append(f"\nStations, {result['stations_envs']:,} episodes:\n\n{table(by_st, 'n_stations')}")
    if result.get("paper_run"):
        r = result["paper_run"]
        parts.append(f"\n## The paper preset's training, in full\n\n`python -m dpdjax.train --preset paper`: "
                     f"{r['wall_s']:.0f} s of wall time in all (training {r['train_wall_s']:.0f} s), peak RSS "
                     f"{r['peak_rss_gib']:.2f} GiB (the largest child process of the benchmark), final bound "
                     f"{r['final_bound_m']:.3f} m.\n")
    return "".join(parts)


def main(argv=None) -> Dict:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=ranged(int, 1), nargs="+", default=[256, 1024, 4096, 16384])
    p.add_argument("--stations", type=ranged(int, 2), nargs="+", default=[3, 5, 8, 16])
    p.add_argument("--stations-envs", type=ranged(int, 1), default=1024)
    p.add_argument("--train-updates", type=ranged(int, 1), default=1)
    p.add_argument("--no-train", action="store_true")
    p.add_argument("--paper-run", action="store_true", help="also train the paper preset in full (~10 min)")
    p.add_argument("--no-env", action="store_true", help="skip the environment rows")
    p.add_argument("--merge", action="store_true",
                   help="keep the rows of kinds not measured now (and the paper run) from an existing OUT.json")
    p.add_argument("--out", default="benchmarks/scaling")
    p.add_argument("--one", nargs=4, metavar=("KIND", "N_ENVS", "N_STATIONS", "UPDATES"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.one:
        _one(a.one[0], *map(int, a.one[1:]))
        return {}
    load_start = list(os.getloadavg())
    paper = paper_run() if a.paper_run else None  # first: its RSS is then the only child's
    jobs = [("envs", n, 3) for n in a.envs] + [("stations", a.stations_envs, L) for L in a.stations]
    rows = []
    kinds = ([] if a.no_env else ["env"]) + ([] if a.no_train else ["train"])
    for kind in kinds:
        for group, n, L in jobs:
            r = _child(kind, n, L, a.train_updates)
            r["group"] = group
            rows.append(r)
            print(f"{kind:5s} n_envs={n:6d} n_stations={L:2d}  " + (r["failed"] if r.get("failed") else
                  f"{r['env_steps_per_s']:10,.0f} env-steps/s  ({r['seconds']:.2f} s, compile {r['compile_s']:.1f} s, "
                  f"peak RSS {r['peak_rss_gib']:.2f} GiB)"), flush=True)
    result = dict(machine=dict(machine(), loadavg=load_start, loadavg_end=list(os.getloadavg())), paper_run=paper,
                  t_max=T_MAX, train_updates=a.train_updates, stations_envs=a.stations_envs,
                  rows=rows)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if a.merge and out.with_suffix(".json").exists():
        old = json.loads(out.with_suffix(".json").read_text())
        result["rows"] = [r for r in old["rows"] if r["kind"] not in kinds] + rows
        result["paper_run"] = paper or old.get("paper_run")
        result["machine_earlier_rows"] = old["machine"]
    out.with_suffix(".json").write_text(json.dumps(result, indent=2))
    out.with_suffix(".md").write_text(markdown(result))
    return result


if __name__ == "__main__":
    main()
