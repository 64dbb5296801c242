"""Agents trained in each location system, and every trained policy scored in every system.

    python -m experiments.system_training --preset {quick,paper} --out DIR [--runs RUNS]
        [--cache CACHE] [--systems dpd dpd_unknown_t0 aoa] [--seeds 0 1 2]

For each system S of ``--systems`` (:data:`dpdjax.systems.SYSTEMS`), agents with messages are
trained on the paper's scenario (default map) with ``EnvConfig(system=S)``:

* paper preset: the run directories ``RUNS/paper_comm_s{seed}`` for "dpd" (the paper runs) and
  ``RUNS/paper_{name}_s{seed}`` otherwise (:data:`RUN_NAMES`; what ``python -m dpdjax.train
  --preset paper --system S`` writes with that ``--out``); a missing or unfinished one is
  trained or resumed (:func:`experiments.runs.train_run_dir`);
* quick preset: the ``quick`` training preset, ``CACHE/quick_{name}_s{seed}``.

Every trained policy is then rolled out greedily on the fixed evaluation starts in every
system's environment (the same starts; the central station's estimator and the reward are the
evaluation system's; the observation fields are the same in every system, so any policy runs
in any). Reported per (trained system, evaluated system): the final bound (mean over the
evaluation episodes of the bound capped at the environment's ``bound_cap``, as the reward sees
it: a geometry whose bearings are all parallel has an infinite aoa bound; then mean over seeds
with its standard error; seeds are the unit), the fraction of episodes ending at the cap, and
its ratio to the evaluated system's oracle (``optimize_geometry`` on the true map with that
system's bound, the preset's baseline budget: 64 starts x 400 steps for paper); per evaluated system, the random policy and Welch's test of the policy trained
for that system against each other policy. Writes DIR/system_training.{json,md,png} (the figure:
the first seed's greedy trajectories of 8 episodes per trained system, in its own system).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Dict, List

import jax
import numpy as np

from dpdjax.baselines.gradient import optimize_geometry
from dpdjax.config import PRESETS
from dpdjax.evaluation import evaluate
from dpdjax.physics import World
from dpdjax.plotting import new_figure, plot_map
from dpdjax.runio import read_run
from dpdjax.systems import SYSTEMS
from experiments.cli import meta, parse, write_results
from experiments.runs import train_run_dir
from experiments.stats import mean_se, welch

RUN_NAMES = {"dpd": "comm", "dpd_unknown_t0": "unknown_t0", "aoa": "aoa"}
"""Run directory name of each system's agents: ``{preset}_{name}_s{seed}`` (dpd: the paper runs)."""
ORACLE_SEED = 0


def run_directory(preset: str, system: str, seed: int, *, runs: Path, cache: Path) -> Path:
    """Where the agents trained for ``system`` with ``seed`` live (module docstring)."""
    return (runs if preset == "paper" else cache) / f"{preset}_{RUN_NAMES[system]}_s{seed}"


def system_config(training: str, system: str):
    """The training preset's (config, hparams) with ``EnvConfig(system=system)``."""
    p = PRESETS[training]
    return dataclasses.replace(p.config, env=dataclasses.replace(p.config.env, system=system)), p.hparams


def in_system(config, system: str):
    """``config`` with its environment switched to ``system`` (the policy is unchanged)."""
    return dataclasses.replace(config, env=dataclasses.replace(config.env, system=system))


def oracle_bound(system: str, n_stations: int, n_starts: int, steps: int) -> float:
    """The best geometry's bound on the default map for ``system``: projected Adam from
    ``n_starts`` random feasible starts on the true map, ``steps`` steps."""
    res = optimize_geometry(World.default(), jax.random.PRNGKey(ORACLE_SEED), n_stations=n_stations,
                            n_starts=n_starts, steps=steps, system=system)
    return float(res.bound)


def table(result: dict) -> str:
    systems = result["systems"]
    lines = ["| trained for \\ scored in | " + " | ".join(systems) + " |",
             "| --- |" + " --- |" * len(systems)]
    for tr in systems:
        cells = []
        for ev in systems:
            c = result["scores"][tr][ev]
            cells.append(f"{c['mean']:.3f} ± {c['se']:.3f} m ({c['ratio_to_oracle']:.3f}x)")
        lines.append(f"| {tr} | " + " | ".join(cells) + " |")
    lines.append("| random policy | " + " | ".join(f"{result['random_bound_m'][ev]:.3f} m" for ev in systems) + " |")
    lines.append("| oracle (gradient, true map) | " + " | ".join(f"{result['oracle_bound_m'][ev]:.3f} m"
                                                              for ev in systems) + " |")
    lines.append("")
    lines.append(f"Final bound after {result['t_max']} steps: mean over {result['eval_episodes']} evaluation "
                 f"episodes (each capped at {result['bound_cap_m']:g} m, as the reward), then mean ± standard "
                 f"error over seeds {result['seeds']} (seeds are the unit); in brackets the ratio to the scored "
                 "system's oracle.")
    capped = [(tr, ev, result["scores"][tr][ev]["fraction_at_cap"]) for tr in systems for ev in systems
              if result["scores"][tr][ev]["fraction_at_cap"] > 0]
    if capped:
        lines.append("Episodes ending at the cap (a singular geometry): " + "; ".join(
            f"trained for {tr}, scored in {ev}: {100 * f:.1f}%" for tr, ev, f in capped) + ".")
    lines.append("")
    for ev in systems:
        for tr, w in result["welch"][ev].items():
            p = "n/a" if w["p"] is None else f"{w['p']:.3g}"
            sig = "significant" if w["significant"] else "not significant"
            lines.append(f"- scored in {ev}: trained for {ev} minus trained for {tr}: "
                         f"{w['difference']:+.3f} ± {w['standard_error']:.3f} m, Welch p = {p} ({sig}, "
                         f"{w['n_a']} + {w['n_b']} seeds)")
    return "\n".join(lines) + "\n"


def figure(path: Path, trajectories: Dict[str, np.ndarray], t_max: int, seed: int) -> None:
    world = World.default()
    fig = new_figure(figsize=(5.2 * len(trajectories), 5))
    axes = np.atleast_1d(fig.subplots(1, len(trajectories)))
    for ax, (system, st) in zip(axes, trajectories.items()):
        plot_map(ax, world, trajectories={f"episode {i}": st[:, i] for i in range(st.shape[1])},
                 title=f"trained and scored in {system}")
        ax.get_legend().remove()
    fig.suptitle(f"Greedy trajectories (seed {seed}, {t_max} steps) of agents trained for each system")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> dict:
    setup = parse(__doc__.split("\n\n")[0], argv, seeds=True, extra=lambda p: p.add_argument(
        "--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS), help="location systems to train and score"))
    preset, args = setup.preset, setup.args
    seeds = setup.seeds if args.seeds else setup.preset.seeds[:3]
    systems = list(dict.fromkeys(args.systems))
    t_start = time.perf_counter()
    policies: Dict[str, List] = {}
    for system in systems:
        config, hparams = system_config(preset.training, system)
        policies[system] = []
        for seed in seeds:
            directory = run_directory(preset.name, system, seed, runs=Path(args.runs), cache=setup.cache)
            train_run_dir(directory, config, hparams, seed, preset=preset.training)
            policies[system].append(read_run(str(directory)))
    per_seed: Dict[str, Dict[str, List[float]]] = {tr: {ev: [] for ev in systems} for tr in systems}
    at_cap: Dict[str, Dict[str, List[float]]] = {tr: {ev: [] for ev in systems} for tr in systems}
    random_bound, trajectories = {}, {}
    for ev in systems:
        for tr in systems:
            for i, run in enumerate(policies[tr]):
                greedy, rand = jax.device_get(evaluate(in_system(run.config, ev), run.runner.policy))
                cap = run.config.env.bound_cap
                final = np.minimum(np.asarray(greedy.bounds[-1]), cap)
                per_seed[tr][ev].append(float(final.mean()))
                at_cap[tr][ev].append(float((final >= cap).mean()))
                # the same starts and noise for every policy: one random-policy figure per system
                random_bound.setdefault(ev, float(np.minimum(np.asarray(rand.bounds[-1]), cap).mean()))
                if tr == ev and i == 0:
                    trajectories[tr] = np.asarray(greedy.stations)[:, :8]
    config0 = policies[systems[0]][0].config
    budget = preset.static
    oracle = {ev: oracle_bound(ev, config0.env.n_stations, budget.n_starts, budget.steps) for ev in systems}
    scores = {tr: {ev: dict(mean_se(per_seed[tr][ev]), per_seed=per_seed[tr][ev],
                            fraction_at_cap=float(np.mean(at_cap[tr][ev])),
                            ratio_to_oracle=float(np.mean(per_seed[tr][ev]) / oracle[ev])) for ev in systems}
              for tr in systems}
    tests = {ev: {tr: welch(per_seed[ev][ev], per_seed[tr][ev]) for tr in systems if tr != ev} for ev in systems}
    result = dict(meta(preset, experiment="system_training"), systems=systems, seeds=list(seeds),
                  t_max=config0.env.t_max, eval_episodes=config0.eval_episodes, bound_cap_m=config0.env.bound_cap,
                  scores=scores,
                  random_bound_m=random_bound, oracle_bound_m=oracle, oracle_starts=budget.n_starts,
                  oracle_steps=budget.steps, welch=tests,
                  runs={s: [str(r.directory) for r in policies[s]] for s in systems})
    figure(setup.out / "system_training.png", trajectories, config0.env.t_max, seeds[0])
    return write_results(setup.out, "system_training", result, table(result), time.perf_counter() - t_start)


if __name__ == "__main__":
    main()
