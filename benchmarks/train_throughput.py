"""Training throughput of the paper preset: env-steps per second of the full update
(rollout plus the VDN/IB actor-critic update), and the trainer's compile time.

    python -m benchmarks.train_throughput [--preset paper] [--updates 5] [--report-overhead]
    python -m benchmarks.train_throughput --preset general_long_final --against general_lean [--rounds 3]

:func:`measure` also serves ``benchmarks.sharding_speedup`` (episodes split over devices).
``--report-overhead`` times the chunk with and without the per-update host callback that moves
the progress bar (:func:`progress_overhead`), alternating the two in one process.
``--against PRESET`` times the two presets' compiled chunks alternately in one process
(:func:`interleaved`): on a VM whose speed drifts, their ratio is steadier than two separate runs.
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax.sharding import episode_mesh, replicate
from dpdjax.timing import best_of, interleaved as interleaved_rounds
from dpdjax.train import init_runner, make_chunk, make_components


def measure(preset: str = "paper", updates: int = 5, n_devices: int = 1, repeats: int = 1) -> dict:
    """env-steps/s of a compiled chunk of ``updates`` updates of the preset (one warm-up call,
    then the best of ``repeats`` timed), its episodes split over ``n_devices`` devices (1: no mesh)."""
    config, hp = PRESETS[preset].config, PRESETS[preset].hparams
    mesh = episode_mesh(n_devices) if n_devices > 1 else None
    runner = replicate(init_runner(make_components(config, mesh), jax.random.PRNGKey(0), hp), mesh)
    t0 = time.perf_counter()
    compiled = make_chunk(config, updates, mesh).lower(runner, hp).compile()
    compile_s = time.perf_counter() - t0
    dt, cpu = best_of(compiled, runner, hp, repeats=repeats)
    steps = updates * config.env_steps_per_update
    return dict(preset=preset, devices=n_devices, updates=updates, n_envs=config.n_envs, t_max=config.env.t_max,
                seconds=dt, cpu_seconds=cpu, compile_s=compile_s, env_steps_per_s=steps / dt,
                device=str(jax.devices()[0]))


def alternated(calls: dict, rounds: int) -> dict:
    """Best wall seconds of each zero-argument call in ``calls`` (name -> call), the calls made
    one after another ``rounds`` times so that the machine's drift hits them alike
    (:func:`dpdjax.timing.interleaved`: each call waited for, its host callbacks included)."""
    times = interleaved_rounds({name: (lambda r, call=call: call()) for name, call in calls.items()}, rounds)
    return {name: min(wall for wall, _ in ts) for name, ts in times.items()}


def interleaved(presets, updates: int = 25, rounds: int = 3) -> dict:
    """Seconds per update of each preset's compiled chunk of ``updates`` updates, the chunks
    called alternately ``rounds`` times in this process (after one warm-up call each), the best
    of each; ``ratio``: the first preset's seconds per update over each one's (> 1: faster than
    the first)."""
    fns = {}
    for name in presets:
        config, hp = PRESETS[name].config, PRESETS[name].hparams
        runner = init_runner(make_components(config), jax.random.PRNGKey(0), hp)
        fn = make_chunk(config, updates).lower(runner, hp).compile()
        jax.block_until_ready(fn(runner, hp))
        fns[name] = (fn, runner, hp, config)
    best = alternated({name: (lambda f=f: f[0](f[1], f[2])) for name, f in fns.items()}, rounds)
    first = presets[0]
    rows = [dict(preset=name, n_envs=fns[name][3].n_envs, s_per_update=best[name] / updates,
                 env_steps_per_s=updates * fns[name][3].env_steps_per_update / best[name],
                 ratio=best[first] / best[name]) for name in presets]
    return dict(updates=updates, rounds=rounds, rows=rows, device=str(jax.devices()[0]),
                loadavg=list(os.getloadavg()))


def progress_overhead(preset: str = "paper", updates: int = 5, rounds: int = 8) -> dict:
    """Seconds of a compiled chunk without and with the per-update ``report`` callback (a no-op
    on the host), alternated ``rounds`` times in this process; the best of each and their ratio."""
    config, hp = PRESETS[preset].config, PRESETS[preset].hparams
    runner = init_runner(make_components(config), jax.random.PRNGKey(0), hp)
    calls = []
    plain = make_chunk(config, updates).lower(runner, hp).compile()
    reported = make_chunk(config, updates, report=lambda *a: calls.append(1)).lower(runner, hp).compile()
    best = alternated({"plain": lambda: plain(runner, hp), "report": lambda: reported(runner, hp)}, rounds)
    return dict(preset=preset, updates=updates, rounds=rounds, plain_s=best["plain"], report_s=best["report"],
                ratio=best["report"] / best["plain"], callbacks=len(calls), device=str(jax.devices()[0]))


def main():
    p = OneLineParser(description=__doc__)
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    p.add_argument("--updates", type=ranged(int, 1), default=5)
    p.add_argument("--report-overhead", action="store_true", help="time the per-update progress callback")
    p.add_argument("--against", choices=sorted(PRESETS), default=None,
                   help="time this preset's chunk alternately with --preset's, in this process")
    p.add_argument("--rounds", type=ranged(int, 1), default=3, help="alternations for --against (>= 1)")
    a = p.parse_args()
    if a.against is not None:
        r = interleaved([a.preset, a.against], a.updates, a.rounds)
        for row in r["rows"]:
            print(f"{row['preset']}: {row['s_per_update']:.3f} s per update ({row['n_envs']} episodes, "
                  f"{row['env_steps_per_s']:,.0f} env-steps/s), x{row['ratio']:.2f} against {a.preset}")
        print(json.dumps(r))
        return
    if a.report_overhead:
        r = progress_overhead(a.preset, a.updates)
        print(f"{r['preset']}: chunk of {r['updates']} updates {r['plain_s']:.2f} s without, {r['report_s']:.2f} s "
              f"with the per-update callback (ratio {r['ratio']:.3f}, {r['callbacks']} callbacks)")
        print(json.dumps(r))
        return
    r = measure(a.preset, a.updates)
    print(f"{r['preset']}: {r['env_steps_per_s']:,.0f} env-steps/s (rollout + update), "
          f"{r['updates']} updates in {r['seconds']:.1f} s, compile {r['compile_s']:.1f} s")
    print(json.dumps(r))


if __name__ == "__main__":
    sys.exit(run_command(main))
