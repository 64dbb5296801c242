"""Paper Fig. 7: final geometries of the trained agents vs GA, PSO and the gradient oracle.

    python -m experiments.fig7_geometry --preset {quick,paper} --out DIR [--runs runs] [--seed 0]

On the default map: the greedy episodes of the agents with messages and of the naive agents
(paper: RUNS/paper_{comm,naive}_s{seed}) from the fixed evaluation starts; GA and PSO (evosax)
and projected gradient descent on the empirical (free-space) model; projected gradient descent
through the CRLB on the true world (the oracle); the circle rule. Every baseline runs with
``n_static`` optimiser keys; all geometries are scored on the true world.

Claim (iii), as numbers: per method, the true-world bound and the number of stations in
low-SNR regions (noise rise > 3 dB) of the plotted geometry (episode 0 / optimiser key 0), and
their means over all evaluation episodes / optimiser keys.

Writes DIR/fig7_geometry.png (left: the trained agents' paths in episode 0; right: the final
geometries) and DIR/fig7_geometry.json.
"""

from __future__ import annotations

import sys

import time
from pathlib import Path

import numpy as np

from dpdjax.baselines import bound_of
from dpdjax.baselines.suite import METHODS, SuiteResult, run_suite
from dpdjax.cliutil import run_command
from dpdjax.physics import World
from dpdjax.plotting import new_figure, plot_map
from dpdjax.runio import atomic_write_json
from experiments import cli
from experiments.rollouts import default_worlds, evaluate_run
from experiments.runs import VARIANT_LABELS
from experiments.stats import mean_std

NAME = "fig7_geometry"
BASELINES = tuple(m for m in METHODS if m != "random placement")
PLOTTED = ("gradient (true world, oracle)", "GA (empirical)", "PSO (empirical)")


def agent_summary(traj, world: World) -> dict:
    """Episode 0's final geometry and the statistics over all evaluation episodes."""
    st = np.asarray(traj.stations[-1], np.float64)  # [N, L, 2]
    b = np.asarray(traj.bounds[-1], np.float64)
    low = np.asarray(traj.in_low_snr[-1])
    return dict(stations_m=st[0].round(1), bound_true_m=float(b[0]),
                bound_empirical_m=float(bound_of(world.empirical(), st[0])),
                stations_in_low_snr=int(low[0].sum()), in_low_snr=low[0],
                noise_rise_db=np.asarray(world.noise_db(st[0]), np.float64).round(2),
                over_episodes=dict(n=int(b.size), bound_true_m=mean_std(b),
                                   stations_in_low_snr_mean=float(low.sum(-1).mean()),
                                   episodes_with_a_station_in_low_snr=float(low.any(-1).mean())))


def static_summary(res: SuiteResult, world: World) -> dict:
    low = res.in_low_snr
    return dict(stations_m=res.stations[0].astype(np.float64).round(1), bound_true_m=float(res.bound_true[0]),
                bound_empirical_m=float(res.bound_empirical[0]), stations_in_low_snr=int(low[0].sum()),
                in_low_snr=low[0], noise_rise_db=np.asarray(world.noise_db(res.stations[0]), np.float64).round(2),
                over_keys=dict(n=int(res.bound_true.size), bound_true_m=mean_std(res.bound_true),
                               bound_empirical_m=mean_std(res.bound_empirical),
                               stations_in_low_snr_mean=float(low.sum(-1).mean()),
                               runs_with_a_station_in_low_snr=float(low.any(-1).mean())),
                wall_s=dict(compile=res.compile_s, run=res.run_s))


def plot(path: Path, world: World, paths: dict, geometries: dict, title: str) -> None:
    fig = new_figure(figsize=(14, 6))
    axes = fig.subplots(1, 2)
    plot_map(axes[0], world, trajectories=paths, title="trained agents, episode 0 (paths and final positions)")
    im = plot_map(axes[1], world, geometries=geometries, title="final geometries (scored on the true world)")
    fig.colorbar(im, ax=axes, label="noise rise (dB)", shrink=0.8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110, bbox_inches="tight")


def main(argv=None) -> dict:
    setup = cli.parse(__doc__, argv, seed="training seed of both variants")
    preset, out, (seed,) = setup.preset, setup.out, setup.seeds
    t0 = time.perf_counter()
    world = World.default()
    methods, paths = {}, {}
    for variant in ("comm", "naive"):
        (run,) = setup.trained(variant)
        greedy, _, c_s, r_s = evaluate_run(preset, run, default_worlds(run.config.eval_episodes))
        label = VARIANT_LABELS[variant]
        methods[label] = dict(agent_summary(greedy, world), source=run.source,
                              wall_s=dict(evaluate_compile=c_s, evaluate=r_s))
        paths[label] = np.asarray(greedy.stations[:, 0])
    static = run_suite(default_worlds(preset.n_static), preset.train.env.n_stations, preset.static, BASELINES,
                       fast_compile=preset.fast_compile)
    for name, res in static.items():
        methods[name] = static_summary(res, world)
    oracle = methods["gradient (true world, oracle)"]["over_keys"]["bound_true_m"]["min"]
    for m in methods.values():
        m["ratio_to_oracle"] = m["bound_true_m"] / oracle
    claim = {name: dict(bound_true_m=m["bound_true_m"], stations_in_low_snr=m["stations_in_low_snr"],
                        mean_stations_in_low_snr=(m.get("over_episodes") or m.get("over_keys"))["stations_in_low_snr_mean"],
                        mean_bound_true_m=(m.get("over_episodes") or m.get("over_keys"))["bound_true_m"]["mean"])
             for name, m in methods.items()}
    result = dict(figure="paper Fig. 7", meta=cli.meta(preset, seed=seed, n_static=preset.n_static,
                                                       low_snr_threshold_db=3.0),
                  oracle_bound_m=oracle, methods=methods, claim_iii=claim, wall_s=time.perf_counter() - t0)
    geoms = {name: methods[name]["stations_m"] for name in ("agents with messages", "naive agents") + PLOTTED}
    short = dict(zip(geoms, ("messages", "naive", "oracle", "GA", "PSO")))
    plot(out / f"{NAME}.png", world, paths, geoms,
         f"Fig. 7 ({preset.name} preset, seed {seed}), true-world bounds: "
         + ", ".join(f"{short[k]} {methods[k]['bound_true_m']:.2f} m" for k in geoms))
    atomic_write_json(out / f"{NAME}.json", result)
    print(f"{'method':32s} {'bound (m)':>10s} {'in low-SNR':>10s} {'mean bound (m)':>15s} {'mean in low-SNR':>16s}")
    for name, c in claim.items():
        print(f"{name:32s} {c['bound_true_m']:10.3f} {c['stations_in_low_snr']:10d} {c['mean_bound_true_m']:15.3f} "
              f"{c['mean_stations_in_low_snr']:16.2f}")
    print(f"wrote {out / (NAME + '.png')} and {NAME}.json ({result['wall_s']:.1f} s)")
    return result


if __name__ == "__main__":
    sys.exit(run_command(main))
