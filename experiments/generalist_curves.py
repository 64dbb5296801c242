"""Learning curves of a generalist preset on the held-out maps: how its greedy policy's ratio to
the per-map oracle moves over training, against sense and search on the same maps.

    python -m experiments.generalist_curves --training general_fast --out DIR [--seeds 0 1]
        [--every 100] [--updates N] [--naive] [--preset {quick,paper}] [--cache CACHE] [--merge JSON ...]
        [--maps-seed K] [--rescore JSON ...]

Maps and methods are those of :mod:`experiments.generalization` (paper: its 256 held-out maps,
key chain 777, the fixed evaluation starts and noise; the oracle by the same suite and budget,
cached in CACHE; sense and search from the same starts); ``--maps-seed K`` draws them from
another key chain, fold_in(PRNGKey(K), i), to score the same trainings on fresh maps. Each seed trains ``--training`` (a
:data:`dpdjax.config.PRESETS` name on random maps with the experiment's station count) from
``PRNGKey(seed)`` as ``python -m dpdjax.train`` does (the same initialisation, key chain and
updates, in compiled chunks of gcd(``--every``, 10) updates instead of ``chunk_updates``).
Every ``--every`` updates (and after the last) the greedy policy is scored on the maps: the
parameters themselves and, where the preset keeps one (``TrainConfig.param_average``), their
moving average, the policy a run deploys. Training time excludes the evaluations. A pipelined
preset (``TrainConfig.pipeline``, e.g. ``general``) trains each update's two halves side by side
on two devices (:mod:`dpdjax.stages`) when there are two: run as a command with such a
``--training``, this module asks JAX for two host devices before it starts; otherwise the same
algorithm runs on one device (each curve records ``pipeline_devices``, as a run's summary does).

Per point: the ratio to the oracle (mean, standard error over maps, median, 90th percentile),
the difference to sense and search paired by map, the fraction of final stations in low-SNR
regions, of maps ending with two stations within ``CLUMP_M``, and the mean largest bearing gap.
The oracle's and sense and search's arrangements on the same maps are recorded beside
(``reference_geometry``). Over seeds (the unit): each seed's final ratio (the deployed policy
at the last update), their mean and standard error, and the seeds' mean ratio per map against
sense and search, paired by map.

``--naive`` trains the naive agents (no message, as ``python -m dpdjax.train --no-comm``).
``--merge JSON ...`` trains nothing: it combines the seeds of earlier outputs of the same
training preset and variant (e.g. one process per seed) into one table. ``--rescore JSON ...``
trains nothing either: it scores the deployed policies saved beside earlier outputs on this
run's maps (e.g. ``--maps-seed 9001`` for policies trained and scored on chain 777), each
seed's curve reduced to that one point (its update, training time and training metric kept). Writes
DIR/generalist_curves_<training>[_naive].{json,md,png} and, per trained seed, the deployed
policy's parameters after the last update, DIR/generalist_curves_<training>[_naive]_s<seed>.msgpack
(:func:`experiments.runs.load_policy` reads them back, to score the same policy on other maps;
``python -m experiments.generalization --policies JSON ...`` scores them beside every baseline).
"""

from __future__ import annotations

if __name__ == "__main__":  # a pipelined --training preset's two host devices, before the imports below start JAX
    import sys

    from dpdjax.stages import request_for_argv
    request_for_argv(sys.argv[1:], flag="--training")

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from dpdjax.cliutil import ranged, run_command
from dpdjax.config import PRESETS, config_to_dict, hparams_to_dict
from dpdjax.env import EnvParams
from dpdjax.errors import UsageError
from dpdjax.evaluation import HELDOUT_MAP_SEED, evaluate, heldout_worlds, run_sense_and_search
from dpdjax.plotting import new_figure
from dpdjax.sharding import replicate
from dpdjax.stages import chunk_for, on_first_device, pipeline_devices, stages_for
from dpdjax.train import init_runner, make_components
from experiments import cli, stats
from experiments.generalization import (GENERALIZATION_PRESETS, ORACLE, SEARCH, TARGET_RATIO, check_same_maps,
                                        geometry, suite_cached)
from experiments.runs import CURVES_EXPERIMENT, load_policy, same_training

NAME = CURVES_EXPERIMENT  # "generalist_curves": experiments.runs reads its saved policies


def _extra(p):
    p.add_argument("--training", required=True, choices=sorted(n for n, q in PRESETS.items() if q.config.random_worlds),
                   help="the training preset (random maps)")
    p.add_argument("--every", type=ranged(int, 1, None), default=100, help="updates between evaluations (>= 1)")
    p.add_argument("--naive", action="store_true",
                   help="train the naive agents (the central station sends no message), as --no-comm does")
    p.add_argument("--merge", nargs="+", default=[], metavar="JSON",
                   help="no training: merge the curves of earlier outputs (one training preset, the same maps)")
    p.add_argument("--updates", type=ranged(int, 1, None), default=None,
                   help="train this many updates instead of the preset's (>= 1; a schedule over n_updates follows it)")
    p.add_argument("--rescore", nargs="+", default=[], metavar="JSON",
                   help="no training: score the deployed policies saved beside earlier outputs on these maps")
    p.add_argument("--maps-seed", type=ranged(int, 0, None), default=HELDOUT_MAP_SEED,
                   help=f"key chain of the held-out maps (default {HELDOUT_MAP_SEED}, the experiment's; another "
                        "chain scores the same trainings on fresh maps)")


def score(config, params, maps, key, oracle, search_ratio, emitters) -> dict:
    """The greedy policy ``params`` on ``maps`` (one episode each): its ratio statistics."""
    greedy, _ = jax.device_get(evaluate(config, params, EnvParams(world=maps), key))
    ratio = np.asarray(greedy.bounds[-1], np.float64) / oracle
    shared, gap = geometry(np.asarray(greedy.stations[-1]), emitters)
    return dict(ratio_mean=float(ratio.mean()), ratio_se=stats.standard_error(ratio),
                ratio_median=float(np.median(ratio)), ratio_p90=float(np.percentile(ratio, 90)),
                minus_search_paired=stats.paired(ratio, search_ratio),
                in_low_snr=float(np.asarray(greedy.in_low_snr[-1]).mean()),
                clumped_fraction=float(shared.mean()), bearing_gap_deg=float(gap.mean()), ratios=ratio.tolist())


def deployed_score(point: dict) -> dict:
    """A curve point's score of the deployed policy: the moving average's where the preset keeps
    one, else the parameters' (a rescored point may hold only the one it was saved as)."""
    return point["average"] if "average" in point else point["params"]


def curve(name: str, seed: int, n_maps: int, every: int, maps, key, oracle, search_ratio, emitters,
          updates: int | None = None, naive: bool = False, save: Path | None = None) -> dict:
    """Train preset ``name`` (``updates`` of them: default the preset's; ``naive``: without
    messages) from ``seed``, scoring the policy every ``every`` updates; ``save``: write the
    deployed policy's parameters after the last update there (msgpack). A pipelined preset
    trains on two devices where there are two (:mod:`dpdjax.stages`) and is scored on one."""
    preset = PRESETS[name]
    config = dataclasses.replace(preset.config, eval_episodes=n_maps, comm=preset.config.comm and not naive,
                                 n_updates=preset.config.n_updates if updates is None else updates)
    hp = preset.hparams
    stages = stages_for(config)
    runner = replicate(init_runner(make_components(config), jax.random.PRNGKey(seed), hp), stages)
    one = lambda tree: on_first_device(tree, stages)
    chunks = {}
    points, train_s, size = [], 0.0, math.gcd(every, 10)
    while int(runner.update) < config.n_updates:
        n = min(size, config.n_updates - int(runner.update))
        if n not in chunks:
            chunks[n] = chunk_for(config, n, stages).lower(runner, hp).compile()
        t0 = time.perf_counter()
        runner, metrics = chunks[n](runner, hp)
        jax.block_until_ready(runner)
        train_s += time.perf_counter() - t0
        if int(runner.update) % every and int(runner.update) < config.n_updates:
            continue
        point = dict(update=int(runner.update), train_s=train_s,
                     train_final_bound_m=float(np.mean(np.asarray(metrics["final_bound"]))),
                     params=score(config, one(runner.params), maps, key, oracle, search_ratio, emitters))
        if runner.average is not None:
            point["average"] = score(config, one(runner.average), maps, key, oracle, search_ratio, emitters)
        deployed = deployed_score(point)
        print(f"{name} seed {seed} update {point['update']} ({train_s:.0f} s): ratio {deployed['ratio_mean']:.3f} "
              f"± {deployed['ratio_se']:.3f}, minus sense and search "
              f"{deployed['minus_search_paired']['difference']:+.3f}", flush=True)
        points.append(point)
    if save is not None:
        deployed = runner.params if runner.average is None else runner.average
        save.write_bytes(serialization.msgpack_serialize(jax.device_get(deployed)))
    return dict(seed=seed, points=points, train_wall_s=train_s,
                pipeline_devices=pipeline_devices(config, stages))


def _output(path, flag: str, training: str, naive: bool) -> dict:
    """An earlier output of this experiment read for ``flag``: it must be of ``training``
    (:func:`experiments.runs.same_training`) and the variant ``naive``."""
    with open(path) as f:
        r = json.load(f)
    if r.get("experiment") != NAME or not same_training(r, training) or r.get("naive", False) != naive:
        raise UsageError(f"{flag}: {path} is not a {NAME} output of --training {training}{' --naive' if naive else ''}")
    return r


def merged(paths, training: str, oracle: np.ndarray, naive: bool) -> list:
    """The curves of earlier outputs of this experiment (``--merge``): the same training preset
    and variant (``naive``) and the same maps (their oracle bounds), one entry per seed."""
    curves = {}
    for path in paths:
        r = _output(path, "--merge", training, naive)
        if not np.allclose(r["oracle_bound_m"], oracle, rtol=1e-4):  # float32 rounding of a recomputed suite
            raise UsageError(f"--merge: {path} was scored on other maps or another oracle")
        for c in r["curves"]:
            if c["seed"] in curves:
                raise UsageError(f"--merge: seed {c['seed']} is in two of the files")
            curves[c["seed"]] = c
    return [curves[s] for s in sorted(curves)]


def rescored(paths, training: str, naive: bool, maps, key, oracle, search_ratio, emitters) -> list:
    """The deployed policies saved beside earlier outputs of this experiment (``--rescore``;
    the same training preset and variant) scored on ``maps``: one curve per seed, reduced to
    its last point with the new score (under "average" or "params", as the output had it) and
    its update, training time and training metric; ``rescored_from`` names the source."""
    curves = {}
    for path in paths:
        r = _output(path, "--rescore", training, naive)
        if r["n_maps"] != oracle.size:
            raise UsageError(f"--rescore: {path} was scored on {r['n_maps']} maps, this preset has {oracle.size}")
        for c in r["curves"]:
            if c["seed"] in curves:
                raise UsageError(f"--rescore: seed {c['seed']} is in two of the files")
            config, params = load_policy(Path(path), c["seed"])
            last = c["points"][-1]
            point = {k: last[k] for k in ("update", "train_s", "train_final_bound_m")}
            point["average" if "average" in last else "params"] = score(config, params, maps, key, oracle,
                                                                        search_ratio, emitters)
            curves[c["seed"]] = dict(seed=c["seed"], points=[point], train_wall_s=c["train_wall_s"],
                                     rescored_from=str(path),
                                     rescored_from_map_seed=r.get("heldout_map_seed", HELDOUT_MAP_SEED))
    return [curves[s] for s in sorted(curves)]


def table(result: dict) -> str:
    s = result["summary"]
    lines = [f"| seed | updates | training (s) | ratio to oracle | median | 90th pct | minus {SEARCH} (paired) | "
             "stations in low-SNR | two within 500 m | largest bearing gap (deg) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in result["curves"]:
        p = c["points"][-1]
        d = deployed_score(p)
        q = d["minus_search_paired"]
        lines.append(f"| {c['seed']} | {p['update']} | {p['train_s']:.0f} | {d['ratio_mean']:.3f} ± {d['ratio_se']:.3f} | "
                     f"{d['ratio_median']:.3f} | {d['ratio_p90']:.3f} | {q['difference']:+.3f} ± {q['standard_error']:.3f} | "
                     f"{d['in_low_snr']:.3f} | {d['clumped_fraction']:.3f} | {d['bearing_gap_deg']:.0f} |")
    q = s["minus_search_paired"]
    policy = "the parameters' moving average" if s["average"] else "the parameters"
    lines += ["", f"`{result['training']}`{' (naive agents)' if result['naive'] else ''} on {result['n_maps']} "
              "held-out maps, the deployed policy "
              f"({policy}) after the last update; "
              f"{SEARCH} {s['search_ratio_mean']:.3f} on the same maps.",
              f"- over seeds (n = {s['n_seeds']}): final ratio {s['ratio_mean']:.3f} ± {s['ratio_se']:.3f}; "
              f"the seeds' mean ratio per map minus {SEARCH}, paired by map, {q['difference']:+.3f} ± "
              f"{q['standard_error']:.3f} (p = {'n/a' if q['p'] is None else format(q['p'], '.3g')}, {q['n']} maps)",
              *[f"- {label}: {g['in_low_snr']:.3f} of stations in low-SNR regions, two within 500 m on "
                f"{g['clumped_fraction']:.3f} of the maps, largest bearing gap {g['bearing_gap_deg']:.0f} deg"
                for label, g in result["reference_geometry"].items()],
              f"- target mean ratio <= {TARGET_RATIO}: {'met' if s['ratio_mean'] <= TARGET_RATIO else 'not met'}"]
    return "\n".join(lines) + "\n"


def plot(path, result: dict) -> None:
    fig = new_figure(figsize=(8, 4.5))
    ax = fig.subplots()
    for i, c in enumerate(result["curves"]):
        u = [p["update"] for p in c["points"]]
        if "params" in c["points"][0]:  # a rescored curve keeps the deployed policy alone
            ax.plot(u, [p["params"]["ratio_mean"] for p in c["points"]], color=f"C{i}", lw=0.8, ls=":",
                    marker="o", label=f"seed {c['seed']}: parameters")
        if "average" in c["points"][0]:
            ax.plot(u, [p["average"]["ratio_mean"] for p in c["points"]], color=f"C{i}", lw=1.5,
                    marker="o", label=f"seed {c['seed']}: moving average")
    ax.axhline(result["summary"]["search_ratio_mean"], color="k", lw=1.0, label=SEARCH)
    ax.axhline(TARGET_RATIO, color="C3", lw=0.8, ls="--", label=f"target {TARGET_RATIO}")
    ax.set_xlabel("update")
    ax.set_ylabel("greedy final bound / per-map oracle (mean)")
    ax.set_title(f"{result['training']} on {result['n_maps']} held-out maps")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> dict:
    setup = cli.parse(__doc__.split("\n\n")[0], argv, seeds=True, presets=GENERALIZATION_PRESETS, extra=_extra)
    preset, out, args = setup.preset, setup.out, setup.args
    if args.merge and args.rescore:
        raise UsageError("--merge and --rescore: give one of them")
    check_same_maps(preset, args.training)
    training = PRESETS[args.training].config
    t0 = time.perf_counter()
    maps = heldout_worlds(preset.n_static, **preset.train.map_kwargs, seed=args.maps_seed)
    key = jax.random.PRNGKey(preset.train.eval_seed)
    best = suite_cached(preset, maps, setup.cache, args.maps_seed)[ORACLE]
    oracle = best.bound_true.astype(np.float64)
    ss = run_sense_and_search(preset.train, maps, key, fast_compile=preset.fast_compile)
    search_ratio = np.asarray(ss.bounds[-1], np.float64) / oracle
    emitters = np.asarray(maps.emitter, np.float64)
    reference = {}  # how the oracle and the rule arrange their stations on these maps
    for label, stations, low in ((ORACLE, best.stations, best.in_low_snr), (SEARCH, ss.stations[-1], ss.in_low_snr[-1])):
        shared, gap = geometry(np.asarray(stations), emitters)
        reference[label] = dict(in_low_snr=float(np.asarray(low).mean()), clumped_fraction=float(shared.mean()),
                                bearing_gap_deg=float(gap.mean()))
    name = f"{NAME}_{args.training}" + ("_naive" if args.naive else "")
    if args.merge:
        curves = merged(args.merge, args.training, oracle, args.naive)
    elif args.rescore:
        curves = rescored(args.rescore, args.training, args.naive, maps, key, oracle, search_ratio, emitters)
    else:
        curves = [curve(args.training, s, preset.n_static, args.every, maps, key, oracle, search_ratio, emitters,
                        args.updates, args.naive, save=out / f"{name}_s{s}.msgpack") for s in setup.seeds]
    finals = [deployed_score(c["points"][-1]) for c in curves]
    per_map = np.mean([f["ratios"] for f in finals], axis=0)
    summary = dict(n_seeds=len(curves), average=training.param_average > 0,
                   final_ratio_per_seed=[f["ratio_mean"] for f in finals],
                   ratio_mean=float(np.mean([f["ratio_mean"] for f in finals])),
                   ratio_se=stats.standard_error([f["ratio_mean"] for f in finals]),
                   search_ratio_mean=float(search_ratio.mean()),
                   minus_search_paired=stats.paired(per_map, search_ratio))
    result = dict(cli.meta(preset, experiment=NAME, seeds_used=[c["seed"] for c in curves]), training=args.training,
                  heldout_map_seed=args.maps_seed,
                  naive=args.naive, rescored=bool(args.rescore),
                  training_config=config_to_dict(training),
                  training_hparams=hparams_to_dict(PRESETS[args.training].hparams),
                  every=args.every, updates=args.updates, n_maps=preset.n_static, oracle_bound_m=oracle.tolist(),
                  search_ratios=search_ratio.tolist(), reference_geometry=reference, curves=curves, summary=summary)
    plot(out / f"{name}.png", result)
    result["wall_s"] = time.perf_counter() - t0
    return cli.write_results(out, name, result, table(result), result["wall_s"])


if __name__ == "__main__":
    import sys
    sys.exit(run_command(main))
