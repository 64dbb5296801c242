"""Generalization: trained agents and every baseline on held-out maps none of them trained on.

    python -m experiments.generalization --preset {quick,paper} --out DIR [--runs RUNS] [--cache CACHE]
        [--seeds 0 1 2] [--compare RUN_DIR ...] [--training PRESET] [--policies JSON ...]

Maps: ``n_static`` held-out maps of the training preset's distribution (paper: 256 maps of the
``general`` preset, random low-SNR regions, three of them cutting the ring of best positions,
and a random emitter in the central half; :func:`dpdjax.evaluation.heldout_worlds`, key chain
777, which training never draws), one episode each from the fixed evaluation starts.

Methods, all scored by the true map's bound after ``t_max`` steps:

* agents with messages and naive agents (paper: ``RUNS/general_{comm,naive}_s{seed}``, what
  ``python -m dpdjax.train --preset general [--no-comm]`` writes there; a missing one is
  trained; quick: the ``general_quick`` preset vmapped over seeds, cached), greedy;
  ``--training PRESET`` trains them with another preset for the same maps instead (e.g.
  ``general_fast``: ``RUNS/general_fast_{comm,naive}_s{seed}``); ``--policies JSON ...``
  scores the deployed policies that :mod:`experiments.generalist_curves` saved beside those
  outputs instead (of ``--training``, both variants; every saved seed, or those of
  ``--seeds``), training nothing;
* sense and search (:mod:`dpdjax.baselines.adaptive`: the agents' observations, moves, step
  budget, starts and noise) and the uniform random policy (same starts and noise);
* placements with a model of the map and the true emitter: the oracle (projected gradient on
  the true map, multi-start), gradient / GA / PSO on the empirical model (the map without its
  low-SNR regions), the circle rule.

Per method: the mean final bound, the ratio to the per-map oracle (mean, standard error over
maps, median, 90th percentile), the fraction of final stations in low-SNR regions, how it
arranged them (the fraction of maps ending with two stations within ``CLUMP_M``, and the mean
largest angle between neighbouring stations' bearings from the true emitter: 120 degrees for
three stations evenly spread, towards 360 for stations on one side), the difference of its ratio
to the agents' with messages paired by map (mean, standard error, p) and the fraction of maps
on which its ratio is below theirs.
Agents' numbers average the seeds on each map. Messages vs naive: Welch's test with seeds as
the unit (each seed's mean ratio over the maps). The targets (mean ratio <= 1.10; below every
baseline by more than twice the paired standard error) are evaluated in ``targets``.
``--compare`` scores other trained run directories (the same station count; e.g. an earlier
version of the preset) on the same maps: each run's mean ratio, and Welch's test of them all
against the agents with messages, runs and seeds as the unit (``compared``); runs of one
configuration (directories that differ only in ``_s<seed>``) also form a group
(``compared.groups``) with its own Welch test and its mean ratio per map against sense and
search, paired by map (and, with ``EnvConfig.rule_action``, how often the greedy policy took the
rule action).

Writes DIR/generalization.{json,md}, DIR/generalization.png (the ratio distributions) and
DIR/generalization_maps.png (six held-out maps: agents' and sense and search's trajectories,
the oracle's geometry). The baselines' results are cached in CACHE (keyed by maps and budget).
"""

from __future__ import annotations

import dataclasses
import re
import time
from pathlib import Path
from typing import Dict

import jax
import numpy as np

from dpdjax.baselines.suite import SuiteBudget, SuiteResult
from dpdjax.cliutil import run_command
from dpdjax.config import PRESETS, config_to_dict
from dpdjax.errors import UsageError
from dpdjax.evaluation import CLUMP_M, HELDOUT_MAP_SEED, ORACLE, clumped, heldout_worlds, largest_bearing_gap, run_sense_and_search
from dpdjax.plotting import new_figure, plot_map
from experiments import cli, stats
from experiments.presets import ExperimentPreset
from experiments.rollouts import evaluate_run
from experiments.runs import VARIANT_LABELS, load_trained, policy_runs
from experiments.suite_cache import suite_cached as cached_suite

NAME = "generalization"
AGENTS, NAIVE = VARIANT_LABELS["comm"], VARIANT_LABELS["naive"]
SEARCH, RANDOM_POLICY = "sense and search", "random policy"
MODEL_METHODS = (ORACLE, "gradient (empirical)", "GA (empirical)", "PSO (empirical)", "circle rule")
TARGET_RATIO = 1.10

GENERALIZATION_PRESETS: Dict[str, ExperimentPreset] = {p.name: p for p in (
    ExperimentPreset(name="quick", training="general_quick", seeds=(0, 1), fast_compile=True,
                     static=SuiteBudget(n_starts=4, steps=30, population=8, generations=10, n_random=16),
                     n_static=16, starts_per_map=1, episodes=2, n_est=10, claim_ii_episodes=4, claim_ii_n_est=4),
    ExperimentPreset(name="paper", training="general", seeds=(0, 1, 2), fast_compile=False,
                     static=SuiteBudget(), n_static=256, starts_per_map=1, episodes=6, n_est=10, claim_ii_episodes=4, claim_ii_n_est=4),
)}


def check_same_maps(preset: ExperimentPreset, training: str, flag: str = "--training") -> None:
    """Refuse (a UsageError naming ``flag``) a training preset that is not for ``preset``'s
    held-out maps: random maps of the same distribution, the same station count."""
    cfg = PRESETS[training].config
    if not cfg.random_worlds or cfg.env.n_stations != preset.train.env.n_stations or cfg.map_kwargs != preset.train.map_kwargs:
        raise UsageError(f"{flag}: {training} trains {cfg.env.n_stations} stations on "
                         f"{cfg.map_kwargs if cfg.random_worlds else 'the default map'}; the {preset.name} preset's "
                         f"maps are for {preset.train.env.n_stations} stations on {preset.train.map_kwargs}")


def with_training(preset: ExperimentPreset, training: str | None) -> ExperimentPreset:
    """``preset`` with its agents trained by the preset ``training`` (``--training``; None:
    unchanged), which must be for the same maps (:func:`check_same_maps`)."""
    if training is None:
        return preset
    check_same_maps(preset, training)
    try:
        return dataclasses.replace(preset, training=training)
    except ValueError as e:
        raise UsageError(f"--training: {e}") from None


def suite_cached(preset: ExperimentPreset, maps, cache: Path, maps_seed: int = HELDOUT_MAP_SEED
                 ) -> Dict[str, SuiteResult]:
    """:func:`run_suite` of the model-based methods on ``maps``, cached in CACHE/suite-<digest>.npz
    (the digest of the map distribution, count, station count, budget and, where it is not the
    default held-out chain, the maps' key chain ``maps_seed``)."""
    train = preset.train
    key = dict(maps=train.map_kwargs, n=preset.n_static, L=train.env.n_stations, budget=dataclasses.asdict(preset.static),
               methods=MODEL_METHODS, fast=preset.fast_compile)
    if maps_seed != HELDOUT_MAP_SEED:  # the default chain keeps the digest it always had
        key["maps_seed"] = maps_seed
    return cached_suite(cache, key, maps, train.env.n_stations, preset.static, MODEL_METHODS,
                        fast_compile=preset.fast_compile)


def geometry(stations: np.ndarray, emitters: np.ndarray) -> tuple:
    """Per map, how a method arranged its final stations [..., maps, L, 2] (m; leading axes,
    e.g. seeds, are averaged): whether two stations ended within ``CLUMP_M`` of each other
    [maps], and the largest angle between neighbouring stations' bearings from the true
    emitter [maps] (degrees; 360 / L: evenly spread)."""
    stations = np.asarray(stations, np.float64)
    lead = stations.shape[:-3]
    gap = largest_bearing_gap(stations, np.broadcast_to(emitters, lead + emitters.shape))
    shared = clumped(stations).astype(np.float64)
    return shared.reshape(-1, shared.shape[-1]).mean(0), gap.reshape(-1, gap.shape[-1]).mean(0)


def method_row(bounds: np.ndarray, oracle: np.ndarray, low: np.ndarray, reference=None, shape=None) -> dict:
    """One method's statistics from its per-map final bounds [maps] (m), the oracle's [maps] and
    the per-map fraction of stations in low-SNR regions [maps]; ``reference``: the per-map
    ratios to pair with (the agents with messages); ``shape``: :func:`geometry`'s per-map
    (clumped, bearing gap)."""
    ratio = bounds / oracle
    row = dict(final_bound_m=float(bounds.mean()), final_bound_se_m=stats.standard_error(bounds),
               ratio_mean=float(ratio.mean()), ratio_se=stats.standard_error(ratio),
               ratio_median=float(np.median(ratio)), ratio_p90=float(np.percentile(ratio, 90)),
               in_low_snr=float(low.mean()), in_low_snr_se=stats.standard_error(low), n_maps=int(ratio.size),
               ratios=ratio.tolist())
    if shape is not None:
        row.update(clumped_fraction=float(shape[0].mean()), bearing_gap_deg=float(shape[1].mean()))
    if reference is not None:
        row["minus_agents_paired"] = stats.paired(ratio, reference)
        row["maps_below_agents"] = float(np.mean(ratio < reference))
    return row


def table(result: dict) -> str:
    rows = result["methods"]
    lines = ["| method | final bound (m) | ratio to oracle: mean ± s.e. | median | 90th pct | "
             f"stations in low-SNR | two stations within {CLUMP_M:.0f} m | largest bearing gap (deg) | "
             "minus agents (paired by map) | maps below agents |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda r, k, spec: "" if k not in r else format(r[k], spec)
    for name, r in rows.items():
        d = r.get("minus_agents_paired")
        paired = "" if d is None else (f"{d['difference']:+.3f} ± {d['standard_error']:.3f}"
                                       + ("" if d["p"] is None else f" (p = {d['p']:.2g})"))
        lines.append(f"| {name} | {r['final_bound_m']:.3f} | {r['ratio_mean']:.3f} ± {r['ratio_se']:.3f} | "
                     f"{r['ratio_median']:.3f} | {r['ratio_p90']:.3f} | {r['in_low_snr']:.3f} | "
                     f"{fmt(r, 'clumped_fraction', '.3f')} | {fmt(r, 'bearing_gap_deg', '.0f')} | {paired} | "
                     f"{fmt(r, 'maps_below_agents', '.2f')} |")
    w, t = result["messages_vs_naive"], result["targets"]
    p = "n/a" if w["p"] is None else f"{w['p']:.3g}"
    lines += ["", f"{result['n_maps']} held-out maps (one episode each, {result['t_max']} steps, "
              f"{result['n_stations']} stations); agents: mean over seeds {result['seeds']} on each map"
              + ("" if result.get("naive_seeds", result["seeds"]) == result["seeds"]
                 else f" (naive agents: seeds {result['naive_seeds']})") + ". "
              "Standard errors over maps; paired differences are the method's ratio minus the agents' "
              "with messages on the same map.",
              "",
              f"- messages vs naive, seeds as the unit (each seed's mean ratio): "
              f"{w['difference']:+.3f} ± {w['standard_error']:.3f}, Welch p = {p} "
              f"({'significant' if w['significant'] else 'not significant'}, {w['n_a']} + {w['n_b']} seeds); "
              f"per seed with messages {np.round(result['per_seed_ratio'][AGENTS], 3).tolist()}, "
              f"naive {np.round(result['per_seed_ratio'][NAIVE], 3).tolist()}",
              *compared_lines(result),
              f"- target mean ratio <= {TARGET_RATIO}: {'met' if t['ratio_met'] else 'not met'} "
              f"({rows[AGENTS]['ratio_mean']:.3f})",
              "- target below every baseline by more than twice the paired s.e.: "
              + ("met" if t["below_every_baseline"] else "not met; not below: " + ", ".join(t["not_below"]))]
    return "\n".join(lines) + "\n"


def compared_group(compared: dict, agents_per_seed: list, search_ratio: np.ndarray) -> dict | None:
    """The ``--compare`` runs: all of them against the agents with messages (runs as the unit,
    Welch: ``minus_agents``), and per group of runs of one configuration (``groups``, keyed by
    the run directory's name without its ``_s<seed>``): the same Welch test, and the group's mean
    ratio per map against sense and search, paired by map."""
    if not compared:
        return None
    labels = {d: re.sub(r"_s\d+$", "", Path(d).name) for d in compared}
    groups = {}
    for label in dict.fromkeys(labels.values()):
        runs = [c for d, c in compared.items() if labels[d] == label]
        per_map = np.mean([c["ratios"] for c in runs], axis=0)
        group = dict(runs=[d for d in compared if labels[d] == label], n_runs=len(runs),
                     minus_agents=stats.welch([c["ratio_mean"] for c in runs], agents_per_seed),
                     ratio_mean=float(per_map.mean()), ratio_se=stats.standard_error(per_map),
                     ratio_median=float(np.median(per_map)), ratio_p90=float(np.percentile(per_map, 90)),
                     in_low_snr=float(np.mean([c["in_low_snr"] for c in runs])),
                     minus_search_paired=stats.paired(per_map, search_ratio))
        fractions = [c["rule_action_fraction"] for c in runs if "rule_action_fraction" in c]
        if fractions:
            group["rule_action_fraction"] = float(np.mean(fractions))
        groups[label] = group
    return dict(runs=compared, minus_agents=stats.welch([c["ratio_mean"] for c in compared.values()], agents_per_seed),
                groups=groups)


def _p(p) -> str:
    return "n/a" if p is None else f"{p:.3g}"


def compared_lines(result: dict) -> list:
    c = result.get("compared")
    if not c:
        return []
    lines = []
    for label, g in c.get("groups", {}).items():
        w, q = g["minus_agents"], g["minus_search_paired"]
        per_run = ", ".join(f"{c['runs'][d]['ratio_mean']:.3f}" for d in g["runs"])
        lines.append(f"- {label} ({g['n_runs']} runs: {per_run}; mean per map {g['ratio_mean']:.3f} ± "
                     f"{g['ratio_se']:.3f}, median {g['ratio_median']:.3f}, p90 {g['ratio_p90']:.3f}, "
                     f"{g['in_low_snr']:.2f} of stations in low-SNR regions): minus agents with messages, runs as "
                     f"the unit {w['difference']:+.3f} ± {w['standard_error']:.3f}, Welch p = {_p(w['p'])} "
                     f"({'significant' if w['significant'] else 'not significant'}, {w['n_a']} + {w['n_b']}); "
                     f"minus sense and search, paired by map {q['difference']:+.3f} ± {q['standard_error']:.3f} "
                     f"(p = {_p(q['p'])}, {q['n']} maps)"
                     + (f"; greedy decisions taking the rule action {g['rule_action_fraction']:.2f}"
                        if "rule_action_fraction" in g else ""))
    return lines


def plot_ratios(path: Path, result: dict) -> None:
    names = list(result["methods"])
    fig = new_figure(figsize=(9, 0.45 * len(names) + 1.5))
    ax = fig.subplots()
    ax.boxplot([result["methods"][n]["ratios"] for n in names], orientation="horizontal", whis=(10, 90), showfliers=False,
               showmeans=True, tick_labels=names)
    ax.axvline(1.0, color="k", lw=0.8)
    ax.axvline(TARGET_RATIO, color="C3", lw=0.8, ls="--", label=f"target {TARGET_RATIO}")
    ax.set_xscale("log")
    ax.invert_yaxis()
    ax.set_xlabel("final bound / per-map oracle (box: quartiles; whiskers: 10th-90th pct; triangle: mean)",
                  fontsize=9)
    ax.set_title(f"{result['n_maps']} held-out maps, {result['n_stations']} stations ({result['preset']} preset; "
                 f"agents: {result.get('training_preset', '?')})")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(True, axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_maps(path: Path, maps, agents_st: np.ndarray, search_st: np.ndarray, oracle_st: np.ndarray,
              ratios: dict, n: int = 6) -> None:
    fig = new_figure(figsize=(15, 10))
    axes = fig.subplots(2, 3).ravel()
    for i, ax in enumerate(axes[:n]):
        world = jax.tree.map(lambda x: x[i], maps)
        plot_map(ax, world, trajectories={"agents (seed 0)": agents_st[:, i], SEARCH: search_st[:, i]},
                 geometries={"oracle": oracle_st[i]},
                 title=f"held-out map {i}: agents {ratios[AGENTS][i]:.2f}x, search {ratios[SEARCH][i]:.2f}x")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _extra(p):
    p.add_argument("--training", default=None, choices=sorted(n for n, q in PRESETS.items() if q.config.random_worlds),
                   help="train the agents with this preset instead (the same maps; run directories "
                        "RUNS/<training>_{comm,naive}_s<seed>)")
    p.add_argument("--policies", nargs="+", default=[], metavar="JSON",
                   help="no training: the agents are the policies saved beside these generalist_curves outputs "
                        "of --training (with messages and --naive)")


def agent_runs(setup: cli.Setup, preset: ExperimentPreset) -> Dict[str, list]:
    """The agents with messages and the naive agents: trained runs of ``preset.training`` for
    the seeds, or (``--policies``) the saved policies of those outputs, all their seeds or
    those of ``--seeds`` (each variant must have every one asked for)."""
    if not setup.args.policies:
        return {AGENTS: setup.trained("comm"), NAIVE: setup.trained("naive")}
    saved = policy_runs(setup.args.policies, preset.training)
    out = {}
    for label, variant in ((AGENTS, "comm"), (NAIVE, "naive")):
        runs = saved[variant]
        if setup.args.seeds is not None:
            have = {r.seed: r for r in runs}
            missing = [s for s in setup.args.seeds if s not in have]
            if missing:
                raise UsageError(f"--policies: no saved policy of the {label} for seeds {missing} "
                                 f"(saved: {sorted(have)})")
            runs = [have[s] for s in setup.args.seeds]
        out[label] = runs
    return out


def main(argv=None) -> dict:
    setup = cli.parse(__doc__.split("\n\n")[0], argv, seeds=True, presets=GENERALIZATION_PRESETS,
                      compare="other run directories to score on the same maps", extra=_extra)
    preset, out = with_training(setup.preset, setup.args.training), setup.out
    setup = setup._replace(preset=preset)
    t0 = time.perf_counter()
    runs = agent_runs(setup, preset)
    train = preset.train
    maps = heldout_worlds(preset.n_static, **train.map_kwargs)
    key = jax.random.PRNGKey(train.eval_seed)
    suite = suite_cached(preset, maps, setup.cache)
    oracle = suite[ORACLE].bound_true.astype(np.float64)
    emitters = np.asarray(maps.emitter, np.float64)  # [maps, 2] m
    per_map, low, shape, per_seed_ratio, trajectories = {}, {}, {}, {}, {}
    for label, rs in runs.items():
        finals, lows, finals_st = [], [], []
        for i, r in enumerate(rs):
            greedy, rand, _, _ = evaluate_run(preset, r, maps, key)
            finals.append(np.asarray(greedy.bounds[-1], np.float64))
            lows.append(np.asarray(greedy.in_low_snr[-1], np.float64).mean(-1))
            finals_st.append(np.asarray(greedy.stations[-1]))
            if i == 0 and label == AGENTS:
                trajectories[AGENTS] = np.asarray(greedy.stations)
                per_map[RANDOM_POLICY] = np.asarray(rand.bounds[-1], np.float64)
                low[RANDOM_POLICY] = np.asarray(rand.in_low_snr[-1], np.float64).mean(-1)
                shape[RANDOM_POLICY] = geometry(np.asarray(rand.stations[-1]), emitters)
        finals = np.stack(finals)  # [seeds, maps]
        per_seed_ratio[label] = (finals / oracle).mean(1).tolist()
        per_map[label] = finals.mean(0)
        low[label] = np.mean(lows, 0)
        shape[label] = geometry(np.stack(finals_st), emitters)
    compared = {}
    for d in setup.args.compare:
        r = load_trained(Path(d), "comm")
        if r.config.env.n_stations != train.env.n_stations:
            raise UsageError(f"compare: {d} has {r.config.env.n_stations} stations, the maps are scored for "
                             f"{train.env.n_stations}")
        greedy, _, _, _ = evaluate_run(preset, r, maps, key)
        ratio = np.asarray(greedy.bounds[-1], np.float64) / oracle
        compared[d] = dict(seed=r.seed, ratio_mean=float(ratio.mean()), ratio_se=stats.standard_error(ratio),
                           ratio_median=float(np.median(ratio)), final_bound_m=float(np.asarray(greedy.bounds[-1]).mean()),
                           in_low_snr=float(np.asarray(greedy.in_low_snr[-1]).mean()), config=config_to_dict(r.config),
                           ratios=ratio.tolist())
        if r.config.env.rule_action:  # how often the greedy policy took the rule's move
            compared[d]["rule_action_fraction"] = float(np.mean(np.asarray(greedy.actions) == r.config.env.n_moves))
    ss = run_sense_and_search(train, maps, key, fast_compile=preset.fast_compile)
    per_map[SEARCH] = np.asarray(ss.bounds[-1], np.float64)
    low[SEARCH] = np.asarray(ss.in_low_snr[-1], np.float64).mean(-1)
    trajectories[SEARCH] = np.asarray(ss.stations)
    shape[SEARCH] = geometry(np.asarray(ss.stations[-1]), emitters)
    for m in MODEL_METHODS:
        per_map[m] = suite[m].bound_true.astype(np.float64)
        low[m] = suite[m].in_low_snr.astype(np.float64).mean(-1)
        shape[m] = geometry(suite[m].stations, emitters)
    order = [AGENTS, NAIVE, SEARCH, *MODEL_METHODS[1:], RANDOM_POLICY, ORACLE]
    ref = per_map[AGENTS] / oracle
    methods = {m: method_row(per_map[m], oracle, low[m], None if m == AGENTS else ref, shape[m]) for m in order}
    baselines = [m for m in order if m not in (AGENTS, ORACLE)]
    not_below = [m for m in baselines
                 if not -methods[m]["minus_agents_paired"]["difference"] < -2 * methods[m]["minus_agents_paired"]["standard_error"]]
    targets = dict(ratio=TARGET_RATIO, ratio_met=bool(methods[AGENTS]["ratio_mean"] <= TARGET_RATIO),
                   below_every_baseline=not not_below, not_below=not_below,
                   rule="agents' mean ratio lower than the baseline's by more than 2 paired standard errors")
    seeds = [r.seed for r in runs[AGENTS]]
    result = dict(cli.meta(preset, experiment=NAME, seeds_used=seeds), n_maps=preset.n_static,
                  n_stations=train.env.n_stations, t_max=train.env.t_max, seeds=seeds,
                  naive_seeds=[r.seed for r in runs[NAIVE]],
                  methods=methods, oracle_bound_m=oracle.tolist(), per_seed_ratio=per_seed_ratio,
                  messages_vs_naive=stats.welch(per_seed_ratio[AGENTS], per_seed_ratio[NAIVE]), targets=targets,
                  runs={k: [r.source for r in v] for k, v in runs.items()},
                  compared=compared_group(compared, per_seed_ratio[AGENTS], per_map[SEARCH] / oracle),
                  suite_wall_s={m: dict(compile=suite[m].compile_s, run=suite[m].run_s) for m in MODEL_METHODS})
    plot_ratios(out / f"{NAME}.png", result)
    plot_maps(out / f"{NAME}_maps.png", maps, trajectories[AGENTS], trajectories[SEARCH],
              suite[ORACLE].stations, {k: per_map[k] / oracle for k in (AGENTS, SEARCH)})
    result["wall_s"] = time.perf_counter() - t0
    return cli.write_results(out, NAME, result, table(result), result["wall_s"])


if __name__ == "__main__":
    import sys
    sys.exit(run_command(main))
