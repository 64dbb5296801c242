"""Paper Fig. 6: trained agents executing the task: CRLB and DPD RMSE per step, and the
agentwise values V_i where agents are in low-SNR regions.

    python -m experiments.fig6_episode --preset {quick,paper} --out DIR [--runs runs] [--seed 0] [--seeds 0 1 2 3 4]

The greedy episodes of the agents with messages (paper: RUNS/paper_comm_s{seed}; quick: the
cached quick training) from the first ``episodes`` fixed evaluation starts on the default map.
At every step t: the error bound B_t = sqrt(trace CRLB) of the geometry after the move, and the
Monte-Carlo RMSE of the eq. 14 DPD estimator (eq. 28; ``dpdjax.estimator.squared_errors`` on
``world.scenario(stations_t)``, full K-snapshot synthesis, whole-map search, ``n_est``
realisations per step). Averaged over episodes as root mean squares, sqrt(mean_e B^2) and
sqrt(mean_e MSE) (B^2 bounds the mean squared error). Agent values
V_i = sum_a pi_i(a) Q_i(a) come from re-running the networks over the trajectory.

Claim (ii): RMSE / bound, sqrt(sum MSE / sum B^2) over a set of (episode, step) pairs (1 = an
efficient estimator at the geometry). ``claim_ii`` is that of the figure's episodes (one seed)
over their final 10 steps. ``claim_ii_all_seeds`` measures it with seeds as the unit: every seed
of ``--seeds`` (default: the preset's) of the agents with messages, ``claim_ii_episodes``
greedy episodes each, every step from the first to the last, ``claim_ii_n_est`` DPD
realisations per step; per seed over all steps, the first and the final 10 steps, the low-SNR
steps (some station in a low-SNR region: noise rise > 3 dB) and the clear steps apart; then
mean and standard error over seeds. A ratio near 1 at every step says the estimator is
efficient wherever the agents go; it does not by itself say that the learned geometry brought
it about.

Writes DIR/fig6_episode.png and DIR/fig6_episode.json.
"""

from __future__ import annotations

import sys

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.cliutil import run_command
from dpdjax.estimator import squared_errors
from dpdjax.physics import World
from dpdjax.plotting import new_figure
from dpdjax.runio import atomic_write_json
from dpdjax.timing import timed
from experiments import cli, stats
from experiments.presets import ExperimentPreset
from experiments.rollouts import agent_values, default_worlds, evaluate_run

NAME = "fig6_episode"
FINAL_STEPS = 10
RMSE_SEED = 28  # noise realisations of the eq. 28 Monte-Carlo RMSE: fold_in(PRNGKey(28), episode)
CLAIM_II_SEED = 29  # claim (ii) over seeds: fold_in(PRNGKey(29), training seed)


def step_squared_errors(preset: ExperimentPreset, stations: np.ndarray, key, n_est: int | None = None) -> tuple:
    """||p_hat - p||^2 of n_est (default ``preset.n_est``) DPD estimates at each geometry.
    stations [T, L, 2] -> ([T, n_est] m^2, compile_s, run_s)."""
    world = World.default()
    h = world.half_extent
    n = preset.n_est if n_est is None else n_est

    def fn(stations, key):
        keys = jax.random.split(key, stations.shape[0])
        return jax.lax.map(lambda a: squared_errors(a[1], world.scenario(a[0]), n, bounds=((-h, h), (-h, h))),
                           (stations, keys))

    return timed(("dpd_mse", n), fn, (jnp.asarray(stations), key), fast=preset.fast_compile)


def ratio_sets(sq_mean: np.ndarray, bounds: np.ndarray, low_step: np.ndarray, k: int) -> dict:
    """sqrt(sum MSE / sum B^2) over the (step, episode) sets of claim (ii), with their sizes.

    sq_mean: [T, E] mean squared DPD error per step and episode (m^2); bounds: [T, E] B_t (m);
    low_step: [T, E] bool, some station in a low-SNR region at that step; k: first / final steps.
    """
    b2 = bounds ** 2
    first, final = np.zeros_like(low_step), np.zeros_like(low_step)
    first[:k], final[-k:] = True, True
    sets = dict(all=np.ones_like(low_step), first_steps=first, final_steps=final, low_snr_steps=low_step,
                clear_steps=~low_step)
    out = {}
    for name, m in sets.items():
        out[name] = float(np.sqrt(sq_mean[m].sum() / b2[m].sum())) if m.any() else None
        out[f"n_{name}"] = int(m.sum())
    return out


def claim_ii_over_seeds(preset: ExperimentPreset, runs) -> dict:
    """Claim (ii) with seeds as the unit (module docstring): per-seed ratios and their mean and
    standard error over seeds."""
    E, n = preset.claim_ii_episodes, preset.claim_ii_n_est
    per_seed, walls = [], dict(evaluate=0.0, dpd_mse=0.0)
    for run in runs:
        greedy, _, c, r = evaluate_run(preset, run, default_worlds(run.config.eval_episodes))
        walls["evaluate"] += c + r
        stations = np.asarray(greedy.stations[:, :E])  # [T, E, L, 2]
        T = stations.shape[0]
        key = jax.random.fold_in(jax.random.PRNGKey(CLAIM_II_SEED), run.seed)
        sq, c, r = step_squared_errors(preset, stations.reshape((T * E,) + stations.shape[2:]), key, n)
        walls["dpd_mse"] += c + r
        sq_mean = np.asarray(sq, np.float64).reshape(T, E, n).mean(-1)
        low_step = np.asarray(greedy.in_low_snr[:, :E]).any(-1)
        per_seed.append(dict(seed=run.seed, **ratio_sets(sq_mean, np.asarray(greedy.bounds[:, :E], np.float64),
                                                         low_step, min(FINAL_STEPS, T))))
    summary = {name: stats.mean_se([p[name] for p in per_seed if p[name] is not None])
               for name in ("all", "first_steps", "final_steps", "low_snr_steps", "clear_steps")
               if any(p[name] is not None for p in per_seed)}
    return dict(per_seed=per_seed, over_seeds=summary, seeds=[r.seed for r in runs], episodes_per_seed=E,
                n_est=n, final_steps=min(FINAL_STEPS, T), rmse_seed=CLAIM_II_SEED,
                definition="per seed: sqrt(sum of squared DPD errors / (n_est * sum of B^2)) over the set's "
                           "(step, episode) pairs; over_seeds: mean and standard error (ddof=1) over seeds; "
                           "low_snr_steps: some station's noise rise > 3 dB after that step",
                wall_s=walls)


def plot(path: Path, steps, bound_rms, rmse_rms, shown: dict, title: str) -> None:
    fig = new_figure(figsize=(7.5, 9))
    axes = fig.subplots(3, 1, sharex=True)
    ax = axes[0]
    ax.plot(steps, bound_rms, "-", color="C0", label="CRLB bound $\\sqrt{\\mathrm{tr}\\,CRLB}$")
    ax.plot(steps, rmse_rms, "o", ms=3, color="C3", label="DPD RMSE (eq. 28)")
    ax.set_yscale("log")
    ax.set_ylabel("error (m)")
    ax.legend(fontsize=8)
    ax.set_title(title)
    v, low, noise = shown["values"], shown["in_low_snr"], shown["noise_db"]
    for i in range(v.shape[1]):
        name = "central" if i == shown["central"] else f"vice {i}"
        axes[1].plot(steps, v[:, i], color=f"C{i}", label=f"station {i} ({name})")
        axes[1].plot(steps[low[:, i]], v[low[:, i], i], "x", color=f"C{i}", ms=6)
        axes[2].plot(steps, noise[:, i], color=f"C{i}")
        axes[2].plot(steps[low[:, i]], noise[low[:, i], i], "x", color=f"C{i}", ms=6)
    axes[1].set_ylabel("agent value $V_i = \\sum_a \\pi_i Q_i$")
    axes[1].legend(fontsize=8, title=f"episode {shown['episode']}; x: in a low-SNR region", title_fontsize=8)
    axes[2].axhline(3.0, color="grey", lw=0.8, ls="--")
    axes[2].set_ylabel("noise rise at station (dB)")
    axes[2].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> dict:
    setup = cli.parse(__doc__, argv, seed="training seed of the agents with messages in the figure", seeds=True)
    preset, out = setup.preset, setup.out
    t0 = time.perf_counter()
    (run,) = setup.trained("comm", [setup.args.seed])
    n_ep = preset.episodes
    greedy, _, c_eval, r_eval = evaluate_run(preset, run, default_worlds(run.config.eval_episodes))
    traj = jax.tree.map(lambda x: x[:, :n_ep], greedy)
    values = agent_values(preset, run, traj)  # [T, E, L]
    stations = np.asarray(traj.stations)  # [T, E, L, 2]
    bounds = np.asarray(traj.bounds, np.float64)  # [T, E]
    low = np.asarray(traj.in_low_snr)  # [T, E, L]
    noise = np.asarray(World.default().noise_db(jnp.asarray(stations)))
    T = bounds.shape[0]
    mse, c_mse, r_mse = [], 0.0, 0.0
    for e in range(n_ep):
        key = jax.random.fold_in(jax.random.PRNGKey(RMSE_SEED), e)
        m, c, r = step_squared_errors(preset, stations[:, e], key)
        mse.append(np.asarray(m, np.float64))
        c_mse, r_mse = c_mse + c, r_mse + r
    sq = np.stack(mse, 1)  # [T, E, n_est]
    rmse = np.sqrt(sq.mean(-1))  # [T, E]
    bound_rms = np.sqrt((bounds ** 2).mean(1))
    rmse_rms = np.sqrt(sq.mean((1, 2)))
    k = min(FINAL_STEPS, T)
    ratio_final = float(np.sqrt(sq[-k:].mean() / (bounds[-k:] ** 2).mean()))
    ratio_steps = rmse_rms / bound_rms
    shown_e = int(np.argmax(low.sum((0, 2))))  # the episode with the most low-SNR station-steps
    steps = np.arange(1, T + 1)
    v_low = values[low]
    v_clear = values[~low]
    # Low-SNR passages happen on the way in, when values are high anyway (V_i estimates the
    # shaped return: the improvement still to come). Compare within the steps up to the last one.
    t_w = int(np.nonzero(low.any((1, 2)))[0].max()) + 1 if low.any() else 0
    window = np.arange(T)[:, None, None] < t_w
    result = dict(
        figure="paper Fig. 6",
        meta=cli.meta(preset, run=run.source, seed=run.seed, n_est=preset.n_est, episodes=n_ep,
                         rmse_seed=RMSE_SEED, estimator="dpdjax.estimator.squared_errors, whole map, "
                         "100 m grid + 10 Newton steps"),
        steps=steps.tolist(),
        bound_m=bounds.T.tolist(), rmse_m=rmse.T.tolist(),
        bound_rms_m=bound_rms.tolist(), rmse_rms_m=rmse_rms.tolist(),
        ratio_per_step=ratio_steps.tolist(),
        claim_ii=dict(rmse_over_bound_final_steps=ratio_final, final_steps=k,
                      monte_carlo_relative_se=float(0.5 * sq[-k:].std() / sq[-k:].mean() / np.sqrt(sq[-k:].size)),
                      definition="sqrt(sum of squared DPD errors / sum of B^2) over the final steps and episodes",
                      rmse_over_bound_first_steps=float(np.sqrt(sq[:k].mean() / (bounds[:k] ** 2).mean())),
                      bound_first_step_m=float(bound_rms[0]), bound_final_step_m=float(bound_rms[-1]),
                      rmse_final_step_m=float(rmse_rms[-1])),
        values=values.transpose(1, 0, 2).tolist(),
        in_low_snr=low.transpose(1, 0, 2).tolist(),
        noise_rise_db=noise.transpose(1, 0, 2).astype(np.float64).round(3).tolist(),
        stations_m=stations.transpose(1, 0, 2, 3).astype(np.float64).round(1).tolist(),
        value_summary=dict(mean_in_low_snr=float(v_low.mean()) if v_low.size else None,
                           mean_clear=float(v_clear.mean()), n_low_station_steps=int(low.sum()),
                           window_steps=t_w,
                           window_mean_clear=float(values[window & ~low].mean()) if t_w else None,
                           note="pooled over agents, steps and episodes; low-SNR steps are mostly early "
                                "(far from the emitter), so this mixes the region's effect with time; window_mean_clear is the "
                                "mean over clear station-steps within the first window_steps steps"),
        claim_ii_all_seeds=claim_ii_over_seeds(preset, setup.trained("comm", setup.seeds)),
        shown_episode=shown_e,
        wall_s=dict(evaluate_compile=c_eval, evaluate=r_eval, dpd_mse_compile=c_mse, dpd_mse=r_mse,
                    total=time.perf_counter() - t0),
    )
    shown = dict(values=values[:, shown_e], in_low_snr=low[:, shown_e], noise_db=noise[:, shown_e],
                 episode=shown_e, central=run.config.env.central)
    plot(out / f"{NAME}.png", steps, bound_rms, rmse_rms, shown,
         f"Fig. 6 ({preset.name}): {n_ep} greedy episodes, RMS over episodes, N_est = {preset.n_est}")
    atomic_write_json(out / f"{NAME}.json", result)
    c = result["claim_ii"]
    print(f"bound {c['bound_first_step_m']:.2f} m -> {c['bound_final_step_m']:.3f} m; "
          f"final RMSE {c['rmse_final_step_m']:.3f} m")
    print(f"claim (ii) RMSE / bound over the final {k} steps: {ratio_final:.3f} "
          f"(Monte-Carlo s.e. ~{c['monte_carlo_relative_se']:.3f}; first {k} steps: "
          f"{c['rmse_over_bound_first_steps']:.3f})")
    a = result["claim_ii_all_seeds"]
    parts = [f"{name} {v['mean']:.3f} ± {v['se']:.3f}" for name, v in a["over_seeds"].items()]
    print(f"claim (ii) over {len(a['seeds'])} seeds x {a['episodes_per_seed']} episodes x every step "
          f"(mean ± s.e. over seeds): " + "; ".join(parts))
    print(f"wrote {out / (NAME + '.png')} and {NAME}.json ({result['wall_s']['total']:.1f} s)")
    return result


if __name__ == "__main__":
    sys.exit(run_command(main))
