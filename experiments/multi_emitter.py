"""Several emitters: trained agents, the oracle and the baselines placing stations for two emitters at once.

    python -m experiments.multi_emitter --preset {quick,paper} --out DIR [--runs RUNS] [--cache CACHE]
        [--seeds 0 1 2] [--compare RUN_DIR ...]

The map: the default map with its second emitter (``World.default(2)``: the paper's emitter at
the centre and one 3.5 km east; waveforms correlated at 0.5), four stations (paper preset
``paper_h2``; quick: ``h2_quick``). The objective everywhere is the environment's: the two
per-emitter bounds (sqrt trace of each emitter's 2 x 2 block of the joint CRLB, the other
position and every gain unknown) combined by their geometric mean ("mean", the reward
-mean_h log10 B_h), unless the training preset says "worst".

Methods, all scored by the final geometry's bounds on the true map:

* agents with messages and naive agents (paper: ``RUNS/paper_h2_{comm,naive}_s{seed}``, what
  ``python -m dpdjax.train --preset paper_h2 [--no-comm]`` writes; a missing one is trained;
  quick: vmapped over seeds and cached), greedy (argmax actions, the message's mean) and
  stochastic (sampled actions and messages, as in training), over the ``eval_episodes`` fixed
  evaluation starts; the uniform random policy on the same starts and noise;
* placements with a model of the map and both emitters: the oracle (projected gradient on the
  true map, multi-start), gradient / GA / PSO on the empirical model (no low-SNR regions), the
  circle rule (a circle around the emitters' centroid enclosing both forbidden discs), random
  placement; each run with ``n_static`` optimiser keys.

Per method: the combined bound, each emitter's bound and the worse of the two (mean and
standard error: over seeds for the agents, each seed's mean over the episodes; over optimiser
keys for the placements), the ratio to the oracle (the best oracle run), and the fraction of
final stations in low-SNR regions. Messages vs naive: Welch's test with seeds as the unit
(greedy and stochastic policies apart). ``--compare`` scores other trained run directories with
the same stations and emitters (e.g. ``--preset paper_h2_worst``, trained on the worst
emitter's bound) on the same starts, greedy and stochastic, one row each; every row is scored
by the same objective and the worse emitter's bound. The baselines are cached in CACHE.

The trade-off: the oracle geometry for each emitter alone (only that emitter transmitting, the
same map) against the one for both, each scored for both emitters; the figure
DIR/multi_emitter.png shows the three geometries and the agents' final geometries on the map,
and each geometry's per-emitter bounds. Writes DIR/multi_emitter.{json,md,png}.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Dict

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.baselines.common import emitter_bounds_of
from dpdjax.baselines.gradient import optimize_geometry
from dpdjax.baselines.suite import METHODS, SuiteBudget
from dpdjax.cliutil import run_command
from dpdjax.config import config_to_dict
from dpdjax.crlb import combine_bounds
from dpdjax.errors import UsageError
from dpdjax.evaluation import ORACLE
from dpdjax.physics import World
from dpdjax.plotting import new_figure, plot_map
from dpdjax.timing import timed
from dpdjax.train import broadcast_world
from experiments import cli, stats
from experiments.presets import ExperimentPreset
from experiments.rollouts import evaluate_run, sample_run
from experiments.runs import VARIANT_LABELS, load_trained
from experiments.suite_cache import suite_cached

NAME = "multi_emitter"
AGENTS, NAIVE = VARIANT_LABELS["comm"], VARIANT_LABELS["naive"]
SAMPLED = " (stochastic policy)"  # the agents' sampled actions and messages, as in training
RANDOM_POLICY = "random policy"
COMPARED = "compared runs, pooled"  # the --compare runs as one group (two or more)
TRADEOFF_SEED = 5  # optimiser key of the trade-off geometries

MULTI_EMITTER_PRESETS: Dict[str, ExperimentPreset] = {p.name: p for p in (
    ExperimentPreset(name="quick", training="h2_quick", seeds=(0, 1), fast_compile=True,
                     static=SuiteBudget(n_starts=4, steps=30, population=8, generations=10, n_random=16),
                     n_static=4, starts_per_map=4, episodes=2, n_est=10, claim_ii_episodes=4, claim_ii_n_est=4),
    ExperimentPreset(name="paper", training="paper_h2", seeds=(0, 1, 2), fast_compile=False,
                     static=SuiteBudget(), n_static=16, starts_per_map=16, episodes=4, n_est=10,
                     claim_ii_episodes=4, claim_ii_n_est=4),
)}


def bounds_row(bounds: np.ndarray, objective: str, oracle_bound: float, low: np.ndarray, unit: str) -> dict:
    """Statistics of one method from the per-emitter bounds of its geometries [n, m, H] (m): n
    units (seeds, optimiser keys) of m geometries each (episodes, random samples); the
    objective, the oracle's combined bound and the per-unit fraction of stations in low-SNR
    regions [n]. Each unit's figure is its mean over its m geometries (the combined bound of
    each geometry first, as the environment's final bound)."""
    combined = np.asarray(combine_bounds(jnp.asarray(bounds), objective), np.float64).mean(1)  # [n]
    per_emitter, worst = bounds.mean(1), bounds.max(-1).mean(1)
    return dict(combined_m=stats.mean_se(combined), emitters_m=[stats.mean_se(per_emitter[:, h])
                                                                for h in range(bounds.shape[-1])],
                worst_m=stats.mean_se(worst), ratio_to_oracle=float(combined.mean() / oracle_bound),
                in_low_snr=float(low.mean()), n=int(bounds.shape[0]), geometries_per_unit=int(bounds.shape[1]),
                unit=unit, per_unit_combined_m=combined.tolist())


def episode_bounds(world: World, stations: np.ndarray, fast: bool) -> np.ndarray:
    """Per-emitter bounds of final geometries [N, L, 2] on ``world``.  -> [N, H] m."""
    b, _, _ = timed(("emitter bounds", world.n_emitters, stations.shape), lambda w, s: emitter_bounds_of(w, s),
                    (world, jnp.asarray(stations)), fast=fast)
    return np.asarray(b, np.float64)


def tradeoff(preset: ExperimentPreset, world: World) -> dict:
    """The oracle geometry for each emitter alone (a world where only it transmits: same map,
    its own forbidden disc) and for all emitters, each scored for every emitter in ``world``."""
    L, b = preset.train.env.n_stations, preset.static
    objective = preset.train.env.emitter_reward
    key = jax.random.PRNGKey(TRADEOFF_SEED)
    geometries = {}
    for h in range(world.n_emitters):
        alone = World.default().replace(emitter=world.emitters[h])
        res, _, _ = timed(("tradeoff", L, b.n_starts, b.steps), lambda w, k: optimize_geometry(
            w, k, n_stations=L, n_starts=b.n_starts, steps=b.steps), (alone, key), fast=preset.fast_compile)
        geometries[f"for emitter {h + 1} alone"] = np.asarray(world.project(res.stations))
    res, _, _ = timed(("tradeoff both", L, b.n_starts, b.steps, objective), lambda w, k: optimize_geometry(
        w, k, n_stations=L, n_starts=b.n_starts, steps=b.steps, objective=objective), (world, key),
        fast=preset.fast_compile)
    geometries["for both"] = np.asarray(res.stations)
    stations = np.stack(list(geometries.values()))
    per_emitter = episode_bounds(world, stations, preset.fast_compile)
    return {name: dict(stations_m=st.tolist(), emitters_m=per_emitter[i].tolist(),
                       combined_m=float(combine_bounds(jnp.asarray(per_emitter[i]), objective)))
            for i, (name, st) in enumerate(geometries.items())}


def table(result: dict) -> str:
    H = result["n_emitters"]
    head = " | ".join(f"emitter {h + 1} (m)" for h in range(H))
    lines = [f"| method | combined bound (m) | {head} | worse emitter (m) | ratio to oracle | "
             "stations in low-SNR | n |",
             "| --- | --- | " + "--- | " * H + "--- | --- | --- | --- |"]
    fmt = lambda d: f"{d['mean']:.3f} ± {d['se']:.3f}" if d["n"] > 1 else f"{d['mean']:.3f}"
    for name, r in result["methods"].items():
        per = " | ".join(fmt(e) for e in r["emitters_m"])
        lines.append(f"| {name} | {fmt(r['combined_m'])} | {per} | {fmt(r['worst_m'])} | "
                     f"{r['ratio_to_oracle']:.3f} | {r['in_low_snr']:.3f} | {r['n']} {r['unit']} |")
    def welch_line(label, w):
        p = "n/a" if w["p"] is None else f"{w['p']:.3g}"
        return (f"- {label}, combined bound, runs (one per seed) as the unit: {w['difference']:+.3f} ± "
                f"{w['standard_error']:.3f} m, Welch p = {p} "
                f"({'significant' if w['significant'] else 'not significant'}, {w['n_a']} + {w['n_b']} runs)")
    lines += ["", f"Map: the default map with {H} emitters at {result['emitters_m']} m "
              f"({result['n_stations']} stations, {result['t_max']} steps, objective "
              f"'{result['objective']}'). Agents: {result['episodes']} evaluation episodes per seed, "
              f"seeds {result['seeds']}; mean ± s.e. over seeds (each seed's mean over episodes); "
              "greedy: argmax actions and the message's mean; stochastic: sampled actions and "
              "messages (as in training), the same starts and noise. "
              "Placements: mean ± s.e. over optimiser keys; the ratio is to the best oracle run "
              f"({result['oracle_best_m']:.3f} m).",
              "",
              welch_line("messages vs naive, greedy", result["messages_vs_naive"]),
              welch_line("messages vs naive, stochastic policies", result["messages_vs_naive_stochastic"]),
              *[welch_line(f"compared runs {vs}, {what}", w)
                for what, tests in (result.get("compared_group") or {}).items() for vs, w in tests.items()],
              "", "Trade-off (oracle geometries, each scored for every emitter):", "",
              "| geometry | combined (m) | " + head + " |", "| --- | --- | " + "--- | " * H]
    for name, r in result["tradeoff"].items():
        lines.append(f"| {name} | {r['combined_m']:.3f} | " + " | ".join(f"{b:.3f}" for b in r["emitters_m"]) + " |")
    return "\n".join(lines) + "\n"


def plot(path: Path, world: World, result: dict, finals: Dict[str, np.ndarray]) -> None:
    """The map with the trade-off's oracle geometries and ``finals`` (label -> the final stations
    [N, L, 2] of one run's greedy episodes), and each geometry's per-emitter bounds."""
    fig = new_figure(figsize=(14, 6))
    ax_map, ax_bar = fig.subplots(1, 2, gridspec_kw=dict(width_ratios=[1.2, 1]))
    geoms = {name: np.asarray(r["stations_m"]) for name, r in result["tradeoff"].items()}
    plot_map(ax_map, world, geometries=geoms, title="oracle geometries and the agents' final stations")
    for (label, final), color in zip(finals.items(), ("k", "C4")):
        st = final.reshape(-1, 2) * 1e-3
        ax_map.plot(st[:, 0], st[:, 1], ".", color=color, ms=3, alpha=0.2, label=f"{label} (final, every episode)")
    ax_map.legend(loc="upper right", fontsize=7)
    H = result["n_emitters"]
    names = list(result["tradeoff"]) + [AGENTS, NAIVE]
    width = 0.8 / H
    for h in range(H):
        vals = [result["tradeoff"][n]["emitters_m"][h] for n in names[:-2]] + \
               [result["methods"][n]["emitters_m"][h]["mean"] for n in names[-2:]]
        ax_bar.bar(np.arange(len(names)) + (h - (H - 1) / 2) * width, vals, width, label=f"emitter {h + 1}")
    ax_bar.set_xticks(np.arange(len(names)), names, rotation=15, fontsize=8)
    ax_bar.set_ylabel("error bound (m)")
    ax_bar.set_yscale("log")
    ax_bar.set_title("each geometry's bound for each emitter (agents: mean over seeds)")
    ax_bar.legend(fontsize=8)
    ax_bar.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def scored_episodes(preset: ExperimentPreset, run, world: World, worlds, key):
    """Per-emitter final bounds [N, H] and low-SNR fractions of ``run``'s greedy and stochastic
    episodes, and its greedy and random-policy trajectories."""
    greedy, rand, _, _ = evaluate_run(preset, run, worlds, key)
    stoch = sample_run(preset, run, worlds, key)
    score = lambda traj: (episode_bounds(world, np.asarray(traj.stations[-1]), preset.fast_compile),
                          np.asarray(traj.in_low_snr[-1], np.float64).mean())
    return score(greedy), score(stoch), greedy, rand


def main(argv=None) -> dict:
    setup = cli.parse(__doc__.split("\n\n")[0], argv, seeds=True, presets=MULTI_EMITTER_PRESETS,
                      compare="other run directories to score on the same starts")
    preset, out = setup.preset, setup.out
    t0 = time.perf_counter()
    train = preset.train
    objective = train.env.emitter_reward
    world = World.default(train.env.n_emitters)
    n = train.eval_episodes
    worlds = broadcast_world(world, n).world
    key = jax.random.PRNGKey(train.eval_seed)
    bounds, low = {}, {}  # method -> per-emitter bounds [units, geometries, H]; low-SNR fraction [units]
    finals = {}  # the first seed's greedy final stations of each variant, for the figure
    for variant, label in (("comm", AGENTS), ("naive", NAIVE)):
        scored = []
        for i, r in enumerate(setup.trained(variant)):
            g, st, greedy, rand = scored_episodes(preset, r, world, worlds, key)
            scored.append((g, st))
            if i == 0:
                finals[f"{label}, seed {r.seed}"] = np.asarray(greedy.stations[-1])
            if i == 0 and variant == "comm":
                bounds[RANDOM_POLICY] = episode_bounds(world, np.asarray(rand.stations[-1]), preset.fast_compile)[None]
                low[RANDOM_POLICY] = np.asarray(rand.in_low_snr[-1], np.float64).mean()[None]
        for j, name in enumerate((label, label + SAMPLED)):
            bounds[name] = np.stack([s[j][0] for s in scored])
            low[name] = np.asarray([s[j][1] for s in scored])
    compared = {}
    for d in setup.args.compare:
        r = load_trained(Path(d), "comm")
        if (r.config.env.n_stations, r.config.env.n_emitters) != (train.env.n_stations, train.env.n_emitters):
            raise UsageError(f"compare: {d} has {r.config.env.n_stations} stations and {r.config.env.n_emitters} "
                             f"emitters, the experiment {train.env.n_stations} and {train.env.n_emitters}")
        g, st, _, _ = scored_episodes(preset, r, world, worlds, key)
        for suffix, (b, lo) in (("", g), (SAMPLED, st)):
            bounds[f"{d}{suffix}"], low[f"{d}{suffix}"] = b[None], np.asarray([lo])
        compared[d] = dict(seed=r.seed, config=config_to_dict(r.config))
    if len(compared) > 1:  # the compared runs as one group, runs as the unit
        for suffix in ("", SAMPLED):
            bounds[COMPARED + suffix] = np.concatenate([bounds[f"{d}{suffix}"] for d in compared])
            low[COMPARED + suffix] = np.concatenate([low[f"{d}{suffix}"] for d in compared])
    suite_key = dict(world="default", n_emitters=world.n_emitters, L=train.env.n_stations, n=preset.n_static,
                     budget=dataclasses.asdict(preset.static), methods=METHODS, objective=objective,
                     fast=preset.fast_compile)
    suite = suite_cached(setup.cache, suite_key, jax.tree.map(lambda x: x[:preset.n_static], worlds),
                         train.env.n_stations, preset.static, METHODS, fast_compile=preset.fast_compile,
                         objective=objective)
    for m in METHODS:
        st = suite[m].stations  # [keys, L, 2] (random placement: [keys, S, L, 2])
        b = episode_bounds(world, st.reshape((-1,) + st.shape[-2:]), preset.fast_compile)
        bounds[m] = b.reshape(st.shape[0], -1, b.shape[-1])
        low[m] = suite[m].in_low_snr.reshape(st.shape[0], -1).astype(np.float64).mean(-1)
    oracle_best = float(np.min(suite[ORACLE].bound_true))
    extra = [f"{d}{suffix}" for d in compared for suffix in ("", SAMPLED)]
    extra += [COMPARED, COMPARED + SAMPLED] if len(compared) > 1 else []
    order = [AGENTS, NAIVE, AGENTS + SAMPLED, NAIVE + SAMPLED, *extra, *[m for m in METHODS if m != ORACLE],
             RANDOM_POLICY, ORACLE]
    units = ({RANDOM_POLICY: "seed (the first's starts)"} | {k: "seeds" for k in order[:4]}
             | {k: "run" for k in extra} | {COMPARED: "runs", COMPARED + SAMPLED: "runs"})
    methods = {m: bounds_row(bounds[m], objective, oracle_best, low[m], units.get(m, "optimiser keys"))
               for m in order}
    per_seed = {k: methods[k]["per_unit_combined_m"] for k in order[:4]}
    group = {}
    if len(compared) > 1:
        for suffix, what in (("", "greedy"), (SAMPLED, "stochastic")):
            runs_ = methods[COMPARED + suffix]["per_unit_combined_m"]
            group[what] = {f"minus {k}": stats.welch(runs_, per_seed[k + suffix]) for k in (AGENTS, NAIVE)}
    result = dict(cli.meta(preset, experiment=NAME, seeds_used=list(setup.seeds)), n_emitters=world.n_emitters,
                  emitters_m=np.asarray(world.emitters).tolist(), n_stations=train.env.n_stations,
                  t_max=train.env.t_max, objective=objective, episodes=n, seeds=list(setup.seeds),
                  methods=methods, oracle_best_m=oracle_best,
                  messages_vs_naive=stats.welch(per_seed[AGENTS], per_seed[NAIVE]),
                  messages_vs_naive_stochastic=stats.welch(per_seed[AGENTS + SAMPLED], per_seed[NAIVE + SAMPLED]),
                  tradeoff=tradeoff(preset, world), compared=compared or None, compared_group=group or None,
                  suite_wall_s={m: dict(compile=suite[m].compile_s, run=suite[m].run_s) for m in METHODS})
    plot(out / f"{NAME}.png", world, result, finals)
    result["wall_s"] = time.perf_counter() - t0
    return cli.write_results(out, NAME, result, table(result), result["wall_s"])


if __name__ == "__main__":
    import sys
    sys.exit(run_command(main))
