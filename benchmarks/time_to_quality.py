"""Time to quality: the greedy policy's bound against training wall seconds, for the paper
preset's trainer with the reference environment, with the environment's fast kernels, and for
the successor preset ``paper_fast``.

    python -m benchmarks.time_to_quality [--configs reference fast paper_fast] [--seeds 0]
                                         [--eval-every 10] [--updates N] [--out benchmarks/time_to_quality]
    python -m benchmarks.time_to_quality --quick --out /tmp/ttq       # the test preset, seconds

Configurations:

* ``reference``: ``PRESETS["paper"]`` exactly (today's trainer, the reference environment; a
  benchmark configuration here, and the ``paper`` user preset);
* ``fast``: the same learner and hyperparameters with ``EnvConfig.fast()``
  (:data:`dpdjax.env.FAST_KERNELS`: the same model to rounding, tested in
  ``tests/test_fast_kernels.py``);
* ``paper_fast``: the user preset ``PRESETS["paper_fast"]`` (the fast environment, narrower
  networks, one epoch in four minibatches, three times the learning rate, 400 updates, the
  final bound's bonus ``shaping="terminal_bonus"``); with
  ``--quick``, the test preset with those changes (:func:`successor_changes`);
* ``paper_fast_pipelined``: ``PRESETS["paper_fast_pipelined"]``, paper_fast with pipelined
  updates (``TrainConfig.pipeline``: each update learns from the previous update's rollout), its
  two halves side by side on two XLA host devices (:mod:`dpdjax.stages`; the process asks for
  them before JAX starts, so this configuration runs alone in its process: ``--include`` the
  others' output). Its curves record ``pipeline_devices``.

Each configuration trains for its preset's updates unless ``--updates`` sets them for all.
Each (configuration, seed) trains from ``PRNGKey(seed)`` in chunks of ``--eval-every`` updates
(one compiled chunk, compiled before the clock starts); after every chunk the greedy policy is
evaluated on the preset's fixed evaluation starts (:func:`dpdjax.evaluation.evaluate`, 256
episodes; the evaluation is not counted in the training wall). The configurations run one after
the other in this process, each seed of one configuration then the next configuration, on
whatever this machine is doing: run it on an idle machine. "Reached" is the first evaluation at
or below :data:`THRESHOLD_M`, 1.05 x the default map's gradient oracle (2.799 m): 2.939 m.
``--include`` adds the runs of earlier ``time_to_quality.json`` files (same preset and
evaluation interval) to the summary, the comparisons of each configuration with the reference
(``NAME_vs_reference``: Welch's test, seeds as the unit, where both sides have two seeds or
more) and the plot. Writes ``OUT/time_to_quality.json`` (every curve point: update, training
wall s, greedy final bound m, the training rollouts' final bound m, the fraction of greedy
episodes ending with two stations closer than ``CLUMP_M`` (sharing a gap of the ring) and the
lowest over the episode's steps of the greedy bound's mean over episodes, which the final bound
exceeds where stations drift off late in the episode) and ``OUT/time_to_quality.png``.
"""

from __future__ import annotations

if __name__ == "__main__":  # the pipelined successor's two host devices, before the imports below start JAX
    import sys

    if "paper_fast_pipelined" in sys.argv[1:]:
        from dpdjax.stages import request_cpu_devices
        request_cpu_devices()

import dataclasses
import datetime
import json
import os
import sys
import time
from typing import Dict, List, Tuple

import jax
import numpy as np

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS, HParams, TrainConfig
from dpdjax.errors import UsageError
from dpdjax.evaluation import clumped, evaluate
from dpdjax.plotting import new_figure
from dpdjax.runio import atomic_write_json
from dpdjax.sharding import replicate
from dpdjax.stages import chunk_for, on_first_device, pipeline_devices, stages_for
from dpdjax.train import init_runner, make_components
from experiments import stats

DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "time_to_quality")
ORACLE_M = 2.799  # gradient oracle on the default map, 3 stations (README, "Baselines")
THRESHOLD_M = 1.05 * ORACLE_M  # "reached": the first greedy evaluation at or below this
CONFIGS = ("reference", "fast", "paper_fast", "paper_fast_pipelined")
PIPELINED = "paper_fast_pipelined"  # trains on two XLA host devices (dpdjax.stages): its own process


def configuration(name: str, preset: str = "paper") -> Tuple[TrainConfig, HParams]:
    """The (TrainConfig, HParams) of a configuration; ``preset``: the reference's preset ("paper";
    "test" for --quick, where ``paper_fast`` is the test preset with paper_fast's changes)."""
    config, hparams = PRESETS[preset].config, PRESETS[preset].hparams
    if name == "fast":
        return dataclasses.replace(config, env=config.env.fast()), hparams
    if name in ("paper_fast", PIPELINED):
        if preset == "paper":
            return PRESETS[name].config, PRESETS[name].hparams
        changes, hp_changes = successor_changes()
        return (dataclasses.replace(config, env=config.env.fast(), pipeline=name == PIPELINED, **changes),
                dataclasses.replace(hparams, **hp_changes))
    if name != "reference":
        raise ValueError(f"configs: must be among {CONFIGS}, got {name!r}")
    return config, hparams


def successor_changes() -> Tuple[Dict, Dict]:
    """The TrainConfig fields (the environment and the update count aside) and the HParams in
    which ``paper_fast`` departs from ``paper``: two {field: paper_fast's value} dicts."""
    def diff(a, b, skip=()):
        return {f.name: getattr(b, f.name) for f in dataclasses.fields(a)
                if f.name not in skip and getattr(b, f.name) != getattr(a, f.name)}
    paper, fast = PRESETS["paper"], PRESETS["paper_fast"]
    return diff(paper.config, fast.config, ("env", "n_updates")), diff(paper.hparams, fast.hparams)


def curve(name: str, seed: int, eval_every: int, updates: int, preset: str, log=print) -> Dict:
    """One training run's curve: greedy bound after every ``eval_every`` updates vs training wall."""
    config, hp = configuration(name, preset)
    config = dataclasses.replace(config, n_updates=updates or config.n_updates)
    updates = config.n_updates
    stages = stages_for(config)  # two stages for a pipelined config where two devices are visible
    runner = replicate(init_runner(make_components(config), jax.random.PRNGKey(seed), hp), stages)
    t0 = time.perf_counter()
    chunk = chunk_for(config, eval_every, stages).lower(runner, hp).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(evaluate(config, on_first_device(runner.policy, stages)))  # compiled before the clock
    wall, points = 0.0, []
    for done in range(eval_every, updates + 1, eval_every):
        t0 = time.perf_counter()
        runner, metrics = chunk(runner, hp)
        jax.block_until_ready(runner.params)
        wall += time.perf_counter() - t0
        greedy, _ = evaluate(config, on_first_device(runner.policy, stages))
        bounds = np.asarray(greedy.bounds)  # [T, N]
        bound = float(bounds[-1].mean())
        sharing = float(clumped(np.asarray(greedy.stations[-1])).mean())
        points.append(dict(update=done, train_wall_s=wall, greedy_final_bound_m=bound,
                           training_final_bound_m=float(np.asarray(metrics["final_bound"])[-1]),
                           greedy_sharing_fraction=sharing,
                           greedy_lowest_step_bound_m=float(bounds.mean(1).min())))
        log(f"  {name} seed {seed}: update {done:4d}  {wall:7.1f} s  greedy {bound:.3f} m")
    steps = updates * config.env_steps_per_update
    return dict(config=name, seed=seed, updates=updates, compile_s=compile_s, train_wall_s=wall, env_steps=steps,
                pipeline_devices=pipeline_devices(config, stages),
                env_steps_per_s=steps / wall, final_greedy_bound_m=points[-1]["greedy_final_bound_m"], points=points)


def first_reach(points: List[Dict], threshold: float) -> Dict | None:
    for p in points:
        if p["greedy_final_bound_m"] <= threshold:
            return dict(update=p["update"], train_wall_s=p["train_wall_s"])
    return None


def plot(runs: List[Dict], threshold: float, path: str) -> None:
    fig = new_figure(figsize=(7, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    colours = {"reference": "tab:blue", "fast": "tab:orange", "paper_fast": "tab:green",
               PIPELINED: "tab:purple"}
    for r in runs:
        xs = [p["train_wall_s"] for p in r["points"]]
        ys = [p["greedy_final_bound_m"] for p in r["points"]]
        ax.plot(xs, ys, color=colours.get(r["config"], "k"), lw=1.3,
                label=f"{r['config']} (seed {r['seed']})")
    ax.axhline(threshold, color="k", ls="--", lw=0.8, label=f"1.05 x oracle = {threshold:.3f} m")
    ax.set_xlabel("training wall time (s, evaluation excluded)")
    ax.set_ylabel("greedy final bound (m), 256 fixed starts")
    ax.set_ylim(0.9 * threshold, 1.6 * threshold)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__)
    p.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS))
    p.add_argument("--seeds", type=ranged(int, 0, 2 ** 32 - 1), nargs="+", default=[0])
    p.add_argument("--eval-every", type=ranged(int, 1), default=10)
    p.add_argument("--updates", type=ranged(int, 1), default=None,
                   help="updates of every configuration (default: each configuration's preset's)")
    p.add_argument("--include", nargs="*", default=[],
                   help="earlier time_to_quality.json files whose runs join this one's summary and plot")
    p.add_argument("--quick", action="store_true", help="the test preset, 4 updates, evaluation every 2")
    p.add_argument("--out", default=DEFAULT_OUT)
    a = p.parse_args(argv)
    preset = "test" if a.quick else "paper"
    eval_every = 2 if a.quick else a.eval_every
    updates = 4 if a.quick else a.updates
    if PIPELINED in a.configs and len(a.configs) > 1:
        raise UsageError(f"--configs: {PIPELINED} trains on two host devices, so it runs in a process of its "
                         "own (the others on one device, as their presets run); give it alone and --include "
                         "the other configurations' time_to_quality.json")
    for name in a.configs:
        n = updates or configuration(name, preset)[0].n_updates
        if n % eval_every:
            raise ValueError(f"updates: must be a multiple of --eval-every = {eval_every}, got {n} ({name})")
    os.makedirs(a.out, exist_ok=True)
    load0 = os.getloadavg()[0]
    included = []
    for path in a.include:
        with open(path) as f:
            earlier = json.load(f)
        if (earlier["preset"], earlier["eval_every"]) != (preset, eval_every):
            raise ValueError(f"include: {path} has another preset or --eval-every")
        included += [dict(r, updates=r.get("updates", earlier.get("updates")), included_from=earlier["date"])
                     for r in earlier["runs"]]
    runs = included + [curve(name, seed, eval_every, updates, preset) for name in a.configs for seed in a.seeds]
    for r in runs:
        r["first_reach"] = first_reach(r["points"], THRESHOLD_M)
    summary = {}
    for name in sorted({r["config"] for r in runs}, key=CONFIGS.index):
        rs = sorted((r for r in runs if r["config"] == name), key=lambda r: r["seed"])
        reached = [r["first_reach"]["train_wall_s"] for r in rs if r["first_reach"]]
        summary[name] = dict(seeds=[r["seed"] for r in rs], env_steps_per_s=[r["env_steps_per_s"] for r in rs],
                             final_greedy_bound_m=[r["final_greedy_bound_m"] for r in rs],
                             first_reach_wall_s=[r["first_reach"]["train_wall_s"] if r["first_reach"] else None
                                                 for r in rs],
                             mean_first_reach_wall_s=float(np.mean(reached)) if len(reached) == len(rs) else None)
    for name in [n for n in summary if n != "reference" and "reference" in summary]:
        # each configuration against the reference, seeds as the unit (Welch)
        ref, other = summary["reference"], summary[name]
        reach_ratio = (other["mean_first_reach_wall_s"] / ref["mean_first_reach_wall_s"]
                       if other["mean_first_reach_wall_s"] and ref["mean_first_reach_wall_s"] else None)
        summary[f"{name}_vs_reference"] = dict(
            env_steps_per_s_ratio=float(np.mean(other["env_steps_per_s"]) / np.mean(ref["env_steps_per_s"])),
            final_bound_welch=(stats.welch(other["final_greedy_bound_m"], ref["final_greedy_bound_m"])
                               if min(len(ref["seeds"]), len(other["seeds"])) >= 2 else None),
            first_reach_welch=(stats.welch(other["first_reach_wall_s"], ref["first_reach_wall_s"])
                               if None not in other["first_reach_wall_s"] + ref["first_reach_wall_s"]
                               and min(len(ref["seeds"]), len(other["seeds"])) >= 2 else None),
            first_reach_wall_ratio=reach_ratio)
    atomic_write_json(os.path.join(a.out, "time_to_quality.json"), dict(
        preset=preset, threshold_m=THRESHOLD_M, oracle_m=ORACLE_M, eval_every=eval_every,
        updates=updates,  # --updates (None: each configuration's preset's; every run records its own)
        runs=runs, summary=summary, device=str(jax.devices()[0]), cpu_count=os.cpu_count(), jax=jax.__version__,
        load_average=[load0, os.getloadavg()[0]],
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")))
    plot(runs, THRESHOLD_M, os.path.join(a.out, "time_to_quality.png"))
    for name, s in summary.items():
        if name.endswith("_vs_reference"):
            welch = s["final_bound_welch"]
            print(f"{name[:-len('_vs_reference')]} / reference: env-steps/s x{s['env_steps_per_s_ratio']:.2f}; "
                  f"first-reach wall x{s['first_reach_wall_ratio'] or float('nan'):.2f}"
                  + (f"; final bound difference {welch['difference']:+.3f} +- {welch['standard_error']:.3f} m"
                     if welch else ""))
            continue
        print(f"{name}: env-steps/s {', '.join(f'{v:,.0f}' for v in s['env_steps_per_s'])}; final greedy "
              f"{', '.join(f'{v:.3f}' for v in s['final_greedy_bound_m'])} m; first <= {THRESHOLD_M:.3f} m at "
              f"{', '.join('never' if v is None else f'{v:.0f} s' for v in s['first_reach_wall_s'])}")
    print(f"wrote {a.out}/time_to_quality.json, .png")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
