"""dpdjax's XLA:CPU options (``dpdjax.xla_options``) against XLA's defaults, workload by workload.

    python -m benchmarks.xla_options [--rounds 2] [--out benchmarks/xla_options.json]
    python -m benchmarks.xla_options --quick --out /tmp/xla_options.json   # tiny sizes (the test)

The variants: ``xla_default`` (XLA's defaults, what ``import dpdjax`` keeps),
``dpdjax_option`` (``DPDJAX_NO_YNN_FUSIONS=1``: YNNPACK fusions off for the whole process) and
``wide_vectors`` (``XLA_FLAGS=--xla_cpu_prefer_vector_width=512``: what ``error_bounds`` is
compiled with, for the whole process). XLA reads its flags once per process, so every variant
runs in a fresh subprocess of this module (``--worker``), and the variants alternate
``--rounds`` times (default, option, wide, default, ...) so that a drift of the machine's speed
falls on all. Each worker times, with the
best of several calls after a warm-up:

* ``error_bound_ms``: ``jax.vmap`` of ``error_bound(world.scenario(s))`` over 4096 geometries
  (L = 3, M = 4) and ``grad_ms`` its ``jax.vmap(jax.grad(...))``;
* ``error_bounds_ms`` / ``grad_bounds_ms``: ``dpdjax.crlb.error_bounds`` over the same batch
  and ``jax.grad`` of its sum (the JSON files of 2026-12-20 were measured with the former
  ``error_bounds``, written with reductions, and carry a row ``error_bounds_direct_ms`` for its
  program compiled with the option per program; neither exists any more);
* ``env_reference`` / ``env_fast``: random-policy env-steps/s of the paper preset's environment
  (and ``EnvConfig.fast()``) at 1024 episodes, 100 steps;
* ``train_paper_fast`` / ``train_paper``: training env-steps/s of a chunk of 5 updates, the
  best of 3 calls (``benchmarks.train_throughput.measure``).

The JSON has every worker's figures, each variant's best over the rounds and the ratio
option / default per workload (> 1: the option is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.runio import atomic_write_json

DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "xla_options.json")
VARIANTS = ("xla_default", "dpdjax_option", "wide_vectors")
WIDE_FLAG = "--xla_cpu_prefer_vector_width=512"  # the wide_vectors variant: dpdjax.xla_options.WIDE_VECTORS for the whole process
# workload -> whether larger is better (rates) or smaller (milliseconds)
HIGHER_IS_BETTER = {"error_bound_ms": False, "grad_ms": False, "error_bounds_ms": False, "grad_bounds_ms": False,
                    "env_reference": True, "env_fast": True, "train_paper_fast": True, "train_paper": True}


def worker(quick: bool) -> dict:
    """The workloads' figures in this process (whatever XLA_FLAGS it started with)."""
    import jax
    import jax.numpy as jnp

    import dpdjax  # noqa: F401  (applies the option where the parent's environment asks for it)
    from benchmarks.env_fast import dpdjax_program
    from benchmarks.run import random_feasible_stations
    from benchmarks.train_throughput import measure
    from dpdjax.crlb import error_bound, error_bounds
    from dpdjax.physics import World
    from dpdjax.xla_options import in_effect

    def best_ms(f, *args, n):
        jax.block_until_ready(f(*args))
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            times.append(time.perf_counter() - t0)
        return 1e3 * min(times)

    G, n_envs, steps, n = (256, 32, 10, 3) if quick else (4096, 1024, 100, 30)
    world = World.create(n_elements=4)
    st = jnp.asarray(random_feasible_stations(0, G, 3, world), jnp.float32)
    per = lambda s, w: error_bound(w.scenario(s))
    out = dict(xla_flags=os.environ.get("XLA_FLAGS", ""), option_in_effect=in_effect(),
               device=str(jax.devices()[0]), geometries=G, n_envs=n_envs, steps=steps)
    out["error_bound_ms"] = best_ms(jax.jit(jax.vmap(per, in_axes=(0, None))), st, world, n=n)
    out["grad_ms"] = best_ms(jax.jit(jax.vmap(jax.grad(per), in_axes=(0, None))), st, world, n=n)
    out["error_bounds_ms"] = best_ms(error_bounds, world, st, n=n)
    out["grad_bounds_ms"] = best_ms(jax.jit(jax.grad(lambda w, s: jnp.sum(error_bounds(w, s)), argnums=1)),
                                    world, st, n=n)
    key = jax.random.PRNGKey(0)
    for name, fast in (("env_reference", False), ("env_fast", True)):
        ms = best_ms(jax.jit(dpdjax_program(fast, n_envs, steps)), key, n=3)
        out[name] = n_envs * steps / (ms / 1e3)
    for preset in (("test",) if quick else ("paper_fast", "paper")):
        out["train_" + ("paper_fast" if quick else preset)] = measure(preset, 2 if quick else 5,
                                                                      repeats=1 if quick else 3)["env_steps_per_s"]
    if quick:
        out["train_paper"] = out["train_paper_fast"]
    return out


def run_variant(variant: str, quick: bool) -> dict:
    env = dict(os.environ)
    flags = " ".join(t for t in env.get("XLA_FLAGS", "").split()
                     if not t.startswith(("--xla_cpu_experimental_ynn", "--xla_cpu_prefer_vector_width")))
    env["XLA_FLAGS"] = f"{flags} {WIDE_FLAG}".strip() if variant == "wide_vectors" else flags
    env.pop("DPDJAX_KEEP_XLA_DEFAULTS", None)
    if variant == "dpdjax_option":
        env["DPDJAX_NO_YNN_FUSIONS"] = "1"
    else:
        env.pop("DPDJAX_NO_YNN_FUSIONS", None)
    cmd = [sys.executable, "-m", "benchmarks.xla_options", "--worker"] + (["--quick"] if quick else [])
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if proc.returncode != 0:
        raise RuntimeError(f"worker ({variant}) failed:\n{proc.stderr[-2000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["variant"] = variant
    return res


def summarise(runs: list) -> dict:
    """Each variant's best figure per workload over the rounds, and variant / default ratios as
    speed-ups (> 1 means the variant is faster): ``speedup_of_option`` for ``dpdjax_option``,
    ``speedup_of_wide_vectors`` for ``wide_vectors`` (variants without runs are left out)."""
    best = {}
    for v in VARIANTS:
        mine = [r for r in runs if r["variant"] == v]
        if mine:
            best[v] = {k: (max if up else min)(r[k] for r in mine) for k, up in HIGHER_IS_BETTER.items()}
    out = dict(best=best)
    for v, name in (("dpdjax_option", "speedup_of_option"), ("wide_vectors", "speedup_of_wide_vectors")):
        if v in best:
            out[name] = {k: (best[v][k] / best["xla_default"][k] if up else best["xla_default"][k] / best[v][k])
                         for k, up in HIGHER_IS_BETTER.items()}
    return out


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__)
    p.add_argument("--rounds", type=ranged(int, 1), default=2)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default=DEFAULT_OUT)
    a = p.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(a.quick)))
        return 0
    runs = []
    for r in range(a.rounds):
        for v in VARIANTS:
            res = run_variant(v, a.quick)
            runs.append(res)
            print(f"round {r + 1} {v:14s} " + "  ".join(f"{k} {res[k]:,.2f}" for k in HIGHER_IS_BETTER), flush=True)
    summary = summarise(runs)
    for k in HIGHER_IS_BETTER:
        print(f"{k:18s} default {summary['best']['xla_default'][k]:>12,.2f}  no YNN "
              f"{summary['best']['dpdjax_option'][k]:>12,.2f} ({summary['speedup_of_option'][k]:.2f}x)  wide vectors "
              f"{summary['best']['wide_vectors'][k]:>12,.2f} ({summary['speedup_of_wide_vectors'][k]:.2f}x)")
    from benchmarks.run import machine_info
    atomic_write_json(a.out, dict(runs=runs, **summary, rounds=a.rounds, quick=a.quick, machine=machine_info(),
                                  date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
