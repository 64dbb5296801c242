"""Paper Fig. 5: learning curves of agents with messages vs naive agents, and the IB loss.

    python -m experiments.fig5_learning_curves --preset {quick,paper} --out DIR [--runs runs] [--seeds 0 1 2 3 4]

paper: reads RUNS/paper_{comm,naive}_s{seed} (``python -m dpdjax.train --preset paper``),
training any that is missing (resumable). quick: a tiny config, both variants vmapped over
seeds, cached under --cache.

Writes DIR/fig5_learning_curves.png (top: average episode return per update, mean and std
band, min/max dashed, over seeds; middle: final-step bound; bottom: L_IB of the agents with
messages) and DIR/fig5_learning_curves.json. The return is the environment's unshaped
sum_t -log10(B_t / 1 m) of the training (sampled) episodes. Claim (i), "messages > naive", is
tested twice, seeds as the unit, by Welch's t-test (:func:`experiments.stats.welch`):
``claim_i`` on the training rollouts (final return: mean over the last 10% of updates, sampled
actions and messages), ``claim_i_greedy`` on the greedy policy (final-step bound of the fixed
evaluation episodes, the run's summary.json or the same evaluation redone).
"""

from __future__ import annotations

import sys

import time
from pathlib import Path

import numpy as np

from dpdjax.cliutil import run_command
from dpdjax.plotting import new_figure
from dpdjax.runio import atomic_write_json
from experiments import cli, stats
from experiments.rollouts import default_worlds, evaluate_run
from experiments.runs import VARIANT_LABELS

NAME = "fig5_learning_curves"


def curves(runs, key: str) -> np.ndarray:
    """[seeds, updates] of one metric (runs truncated to the shortest)."""
    n = min(len(r.metrics[key]) for r in runs)
    return np.stack([np.asarray(r.metrics[key][:n], np.float64) for r in runs])


def claim_messages_beat_naive(final_comm: np.ndarray, final_naive: np.ndarray) -> dict:
    """Difference of mean final returns (comm - naive), its standard error over seeds, Welch's
    test (:func:`experiments.stats.welch`) and the verdicts."""
    w = stats.welch(final_comm, final_naive)
    d, se = w["difference"], w["standard_error"]
    return dict(difference=d, standard_error=se, t_statistic=w["t"], welch=w,
                messages_better=bool(d > 0), messages_better_by_2se=bool(d > 2 * se),
                definition="mean over seeds of the final return (mean over the last 10% of updates), "
                           "comm minus naive; standard error sqrt(s_c^2/n_c + s_n^2/n_n), ddof=1")


def greedy_final_bounds(preset, runs) -> np.ndarray:
    """Per seed: the greedy policy's mean final-step bound (m) over the fixed evaluation episodes
    of the default map (the summary's ``final_bound_m`` where the run has one)."""
    out = []
    for r in runs:
        if r.summary and "final_bound_m" in r.summary:
            out.append(float(r.summary["final_bound_m"]))
        else:
            greedy, _, _, _ = evaluate_run(preset, r, default_worlds(r.config.eval_episodes))
            out.append(float(np.asarray(greedy.bounds[-1], np.float64).mean()))
    return np.array(out)


def verdict(w: dict, what: str) -> str:
    """One line: the difference, its standard error, Welch's t, df and p, and the verdict at 5%."""
    if w["p"] is None:
        return f"{what}: {w['difference']:+.4g} (no spread: no test)"
    sig = "significant" if w["significant"] else "NOT significant"
    return (f"{what}: {w['difference']:+.4g} ± {w['standard_error']:.2g} (s.e.), Welch t = {w['t']:.2f}, "
            f"df = {w['df']:.1f}, p = {w['p']:.3f}: {sig} at 5% (n = {w['n_a']} + {w['n_b']} seeds)")


def plot(path: Path, x: np.ndarray, series: dict, title: str) -> None:
    fig = new_figure(figsize=(7, 8.5))
    axes = fig.subplots(3, 1, sharex=True)
    panels = [("episode_return", "average return\n(sum of -log10 B)", False),
              ("final_bound", "final-step bound (m)", True), ("ib_loss", "IB loss $L_{IB}$", False)]
    for ax, (key, label, log) in zip(axes, panels):
        for i, (variant, curves_) in enumerate(series.items()):
            if key not in curves_ or (key == "ib_loss" and variant == "naive"):
                continue  # naive agents send nothing: their L_IB is identically 0
            c = curves_[key]
            m, s = c.mean(0), c.std(0)
            ax.plot(x, m, color=f"C{i}", label=f"{VARIANT_LABELS[variant]} ({c.shape[0]} seeds)")
            ax.fill_between(x, m - s, m + s, color=f"C{i}", alpha=0.25, lw=0)
            ax.plot(x, c.min(0), "--", color=f"C{i}", lw=0.6)
            ax.plot(x, c.max(0), "--", color=f"C{i}", lw=0.6)
        ax.set_ylabel(label)
        if log:
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("update")
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> dict:
    setup = cli.parse(__doc__, argv, seeds=True)
    preset, out, seeds = setup.preset, setup.out, setup.seeds
    t0 = time.perf_counter()
    runs = {v: setup.trained(v) for v in ("comm", "naive")}
    keys = ("episode_return", "final_bound", "ib_loss", "message_bits", "message_active_dims")
    series = {v: {k: curves(rs, k) for k in keys} for v, rs in runs.items()}
    n_updates = series["comm"]["episode_return"].shape[1]
    x = np.arange(1, n_updates + 1)
    final = {v: np.array([stats.final_mean(c) for c in s["episode_return"]]) for v, s in series.items()}
    per_variant = {}
    for v, rs in runs.items():
        s = series[v]
        per_variant[v] = dict(
            label=VARIANT_LABELS[v], seeds=[r.seed for r in rs],
            final_return=dict(stats.mean_std(final[v], ddof=1), per_seed=final[v].tolist()),
            final_bound_m=stats.mean_std([stats.final_mean(c) for c in s["final_bound"]], ddof=1),
            final_ib_loss=stats.mean_std([stats.final_mean(c) for c in s["ib_loss"]], ddof=1),
            greedy_eval_final_bound_m=[r.summary["final_bound_m"] for r in rs] if all(r.summary and
                                      "final_bound_m" in r.summary for r in rs) else None,
            train_wall_s=[r.train_wall_s for r in rs], sources=[r.source for r in rs],
            curves={k: dict(mean=s[k].mean(0).tolist(), std=s[k].std(0).tolist(), min=s[k].min(0).tolist(),
                            max=s[k].max(0).tolist()) for k in keys})
    greedy = {v: greedy_final_bounds(preset, rs) for v, rs in runs.items()}
    ib = series["comm"]["ib_loss"]
    k = max(1, n_updates // 10)
    result = dict(
        figure="paper Fig. 5",
        meta=cli.meta(preset, seeds_used=list(seeds)),
        n_updates=n_updates,
        final_fraction=stats.FINAL_FRACTION,
        std_definition="std over seeds (ddof=1 in summaries; the curves' bands use ddof=0)",
        variants=per_variant,
        claim_i=dict(claim_messages_beat_naive(final["comm"], final["naive"]),
                     measured_on="training rollouts (sampled actions and messages): per seed, the mean "
                                 "episode return over the last 10% of updates"),
        claim_i_greedy=dict(welch=stats.welch(greedy["comm"], greedy["naive"]),
                            per_seed={v: g.tolist() for v, g in greedy.items()},
                            measured_on=f"greedy policy: per seed, the mean final-step bound (m) over the "
                                        f"{preset.train.eval_episodes} fixed evaluation episodes of the default map; "
                                        f"difference comm - naive (negative: messages better)"),
        ib_loss_first_10pct=float(ib[:, :k].mean()), ib_loss_last_10pct=float(ib[:, -k:].mean()),
        wall_s=time.perf_counter() - t0,
    )
    plot(out / f"{NAME}.png", x, series,
         f"Fig. 5 ({preset.name} preset): {len(seeds)} seeds, mean ± std, min/max dashed")
    atomic_write_json(out / f"{NAME}.json", result)
    c = result["claim_i"]
    print(f"final return: messages {per_variant['comm']['final_return']['mean']:.2f} ± "
          f"{per_variant['comm']['final_return']['std']:.2f}, naive {per_variant['naive']['final_return']['mean']:.2f} ± "
          f"{per_variant['naive']['final_return']['std']:.2f} (std over {len(seeds)} seeds)")
    print(f"claim (i) messages - naive = {c['difference']:+.2f} ± {c['standard_error']:.2f} (s.e.): "
          f"messages better: {c['messages_better']}, by > 2 s.e.: {c['messages_better_by_2se']}")
    print(verdict(c["welch"], "claim (i), training rollouts: final return, messages - naive"))
    print(verdict(result["claim_i_greedy"]["welch"], "claim (i), greedy policy: final bound (m), messages - naive"))
    print(f"IB loss: first 10% {result['ib_loss_first_10pct']:.4f} -> last 10% {result['ib_loss_last_10pct']:.4f}")
    print(f"wrote {out / (NAME + '.png')} and {NAME}.json ({result['wall_s']:.1f} s)")
    return result


if __name__ == "__main__":
    sys.exit(run_command(main))
