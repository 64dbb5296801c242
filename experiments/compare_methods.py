"""Comparison table: final error bounds of the trained agents and the geometry baselines, on
the default map and on held-out random maps, and the message size with and without the IB term.

    python -m experiments.compare_methods --preset {quick,paper} --out DIR [--runs runs] [--seeds 0 1 2 3 4]

Methods: agents with messages and naive agents (paper: RUNS/paper_{comm,naive}_s{seed}),
agents with messages trained without the IB term (``HParams(ib_lambda=0)``, first seed;
paper: trained here once into --cache, ~10 min, resumable), the gradient oracle on the true
world, gradient / GA / PSO on the empirical model, the circle rule, random placement, the
random policy and the start geometry. All scored by the true-world bound.

Default map: agents run greedily from the CLI's fixed evaluation starts (eval_episodes, key
eval_seed); the per-seed mean over starts is averaged over seeds. Baselines run with n_static
optimiser keys (the circle rule with n_static ring phases). Held-out maps: n_static maps
``World.random(fold_in(PRNGKey(777), i))`` (training saw only the default map), agents from
starts_per_map starts each, baselines once per map; the ratio to the oracle is taken per map.
Each std says what it is over (``std_over``) and lists those values (``values``).

Claim (iii), per world (``claim_iii``): the fraction of final stations in low-SNR regions, with
standard errors over seeds (agents, default map), optimiser keys (baselines, default map) or
maps (held-out), and on the held-out maps the agents' difference to GA, PSO and the oracle
paired by map.

Writes DIR/compare_methods.json, DIR/compare_methods.md (the tables) and DIR/compare_methods.png.
"""

from __future__ import annotations

import sys

import time
from pathlib import Path

import numpy as np

from dpdjax.baselines.suite import SuiteResult, run_suite
from dpdjax.cliutil import run_command
from dpdjax.evaluation import CLUMP_M, clumped, heldout_worlds, repeat_worlds
from dpdjax.plotting import new_figure
from experiments import cli, stats
from experiments.rollouts import default_worlds, evaluate_run
from experiments.runs import VARIANT_LABELS, VARIANTS
from experiments.stats import final_mean

NAME = "compare_methods"
ORACLE = "gradient (true world, oracle)"


def agent_rows(preset, runs, worlds, n_maps):
    """Per-variant rows on a batch of worlds ([N] = n_maps x starts, map-major; n_maps = 1 for
    the default map) plus the random-policy and start rows (the same for every run)."""
    rows, extra = {}, {}
    for variant, rs in runs.items():
        per_seed, low, shared, walls = [], [], [], []
        for r in rs:
            greedy, rand, c_s, r_s = evaluate_run(preset, r, worlds)
            b = np.asarray(greedy.bounds[-1], np.float64).reshape(n_maps, -1)  # [maps, starts]
            per_seed.append(b)
            low.append(np.asarray(greedy.in_low_snr[-1], np.float64).reshape(n_maps, -1).mean(1))  # [maps]
            shared.append(clumped(np.asarray(greedy.stations[-1])).mean())
            walls.append(dict(evaluate_compile=c_s, evaluate=r_s, train=r.train_wall_s))
            if not extra:
                extra["random policy (same starts)"] = np.asarray(rand.bounds[-1], np.float64).reshape(n_maps, -1)
                extra["start geometry"] = np.asarray(greedy.prev_bounds[0], np.float64).reshape(n_maps, -1)
                extra["_low"] = {"random policy (same starts)": float(np.asarray(rand.in_low_snr[-1]).mean())}
        rows[variant] = dict(bounds=np.stack(per_seed), in_low=float(np.mean(low)), low=np.stack(low), walls=walls,
                             seeds=[r.seed for r in rs], shared=float(np.mean(shared)),
                             shared_per_seed=[float(x) for x in shared])
    return rows, extra


CLAIM_III_METHODS = ("GA (empirical)", "PSO (empirical)", ORACLE)


def claim_iii(agents: dict, static: dict, heldout: bool) -> dict:
    """Claim (iii): the fraction of final stations in low-SNR regions (noise rise > 3 dB).

    Default map: agents per seed (mean and standard error over seeds), baselines per optimiser
    key (over keys). Held-out maps: per map (agents: mean over seeds, starts and stations), and
    the agents' difference to each baseline paired by map (:func:`experiments.stats.paired`).
    """
    out = {}
    for v, a in agents.items():
        per_seed_map = a["low"]  # [seeds, maps]
        unit = per_seed_map.mean(0) if heldout else per_seed_map.mean(1)
        out[VARIANT_LABELS[v]] = dict(stats.mean_se(unit), unit="map" if heldout else "seed", values=unit.tolist())
    for name in CLAIM_III_METHODS:
        per = static[name].in_low_snr.reshape(static[name].in_low_snr.shape[0], -1).mean(1).astype(np.float64)
        out[name] = dict(stats.mean_se(per), unit="map" if heldout else "optimiser key", values=per.tolist())
    result = dict(fractions=out)
    if heldout:
        result["paired_by_map"] = {
            f"{VARIANT_LABELS[v]} - {name}": stats.paired(agents[v]["low"].mean(0), out[name]["values"])
            for v in agents for name in CLAIM_III_METHODS}
    result["definition"] = ("fraction of the final stations whose noise rise exceeds 3 dB; held-out: per map, "
                            "paired differences over maps; default map: mean and s.e. over seeds (agents) or "
                            "optimiser keys (baselines)")
    return result


def summarise_agents(b: np.ndarray, oracle_per_map: np.ndarray, heldout: bool, *, policy: bool = True) -> dict:
    """b [seeds, maps, starts] m (policy=False: the start geometries, no seeds). ``values``: what
    mean and std are over (held-out: per map; default map: every episode of every seed)."""
    seed_map = b.mean(-1)  # [seeds, maps]
    seeds = f" and {b.shape[0]} seed{'s' if b.shape[0] > 1 else ''}" if policy else ""
    if heldout:
        per_map = seed_map.mean(0)
        return dict(mean=float(per_map.mean()), std=float(per_map.std()), values=per_map.tolist(),
                    std_over=f"{per_map.size} held-out maps (each: mean over {b.shape[2]} starts{seeds})",
                    std_over_episodes=float(b.std()), std_over_seeds=float(seed_map.mean(1).std()),
                    ratio_to_oracle=float((seed_map / oracle_per_map).mean()))
    per_seed = seed_map[:, 0]
    return dict(mean=float(per_seed.mean()), std=float(b.std()), values=b.ravel().tolist(),
                std_over=f"{b.shape[2]} evaluation starts" + (f" x {b.shape[0]} seeds (pooled)" if b.shape[0] > 1 else ""),
                std_over_seeds=float(per_seed.std()), per_seed=per_seed.tolist(),
                ratio_to_oracle=float(per_seed.mean() / oracle_per_map.mean()))


def summarise_static(name: str, res: SuiteResult, oracle_per_map: np.ndarray, heldout: bool) -> dict:
    """One baseline's row; ``values``: what mean and std are over (per map or optimiser key;
    random placement on the default map: every placement)."""
    bt = res.bound_true.reshape(res.bound_true.shape[0], -1).astype(np.float64)  # [B, S] (S = 1 but random)
    per_world = bt.mean(1)
    values = bt.ravel() if name == "random placement" and not heldout else per_world
    if name == "random placement":
        what = f"{bt.shape[1]} random placements per map, then {bt.shape[0]} maps" if heldout \
            else f"{bt.size} random placements"
    elif name == "circle rule":
        what = f"{bt.shape[0]} held-out maps (ring phase varied)" if heldout else f"{bt.shape[0]} ring phases"
    else:
        what = f"{bt.shape[0]} held-out maps (one optimiser run each)" if heldout else f"{bt.shape[0]} optimiser keys"
    ratio = (per_world / oracle_per_map).mean() if heldout else per_world.mean() / oracle_per_map.mean()
    return dict(mean=float(per_world.mean()), std=float(values.std()), values=values.tolist(), std_over=what,
                ratio_to_oracle=float(ratio),
                bound_empirical_mean=float(res.bound_empirical.mean()),
                shared_position=float(clumped(res.stations).mean()),
                in_low_snr=float(res.in_low_snr.mean()), wall_s=dict(compile=res.compile_s, run=res.run_s))


def table(title: str, rows: dict) -> str:
    lines = [f"### {title}", "",
             "| method | final bound (m), mean | std (m) | std over | / oracle | stations in low-SNR | "
             f"two stations within {CLUMP_M:.0f} m | message bits | active dims | wall (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        bits = "" if r.get("message_bits") is None else f"{r['message_bits']:.3f}"
        dims = "" if r.get("message_active_dims") is None else f"{r['message_active_dims']:.1f}"
        wall = "" if r.get("wall_note") is None else r["wall_note"]
        low = "" if r.get("in_low_snr") is None else f"{r['in_low_snr']:.3f}"
        shared = "" if r.get("shared_position") is None else f"{r['shared_position']:.3f}"
        lines.append(f"| {name} | {r['mean']:.3f} | {r['std']:.3f} | {r['std_over']} | {r['ratio_to_oracle']:.3f} | "
                     f"{low} | {shared} | {bits} | {dims} | {wall} |")
    return "\n".join(lines) + "\n\n"


def plot(path: Path, tables: dict, title: str) -> None:
    fig = new_figure(figsize=(7 * len(tables), 5.5))
    axes = fig.subplots(1, len(tables), sharey=True, sharex=True)
    for ax, (name, rows) in zip(np.atleast_1d(axes), tables.items()):
        labels = list(rows)
        m = np.array([rows[k]["mean"] for k in labels])
        s = np.array([rows[k]["std"] for k in labels])
        y = np.arange(len(labels))
        for i in y:  # the lower error bar is cut at 10% of the mean (log axis)
            ax.errorbar(m[i], i, xerr=[[min(s[i], 0.9 * m[i])], [s[i]]], fmt="o", color=f"C{i % 10}", capsize=3)
        ax.set_yticks(y, labels, fontsize=8)
        ax.set_xscale("log")
        ax.grid(True, axis="x", which="both", alpha=0.3)
        ax.set_xlabel("final error bound on the true world (m), mean ± std")
        ax.set_title(name, fontsize=10)
    np.atleast_1d(axes)[0].invert_yaxis()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> dict:
    setup = cli.parse(__doc__, argv, seeds=True)
    preset, out, seeds = setup.preset, setup.out, setup.seeds
    t0 = time.perf_counter()
    runs = {v: setup.trained(v, seeds if v != "comm_noib" else seeds[:1]) for v in ("comm", "naive", "comm_noib")}
    # Message size at the end of training: mean over the last 10% of updates, then over seeds.
    messages = {}
    for v, rs in runs.items():
        # (naive agents: the trainer reports 0 bits and 0 active dims, update_step)
        bits = [final_mean(r.metrics["message_bits"]) for r in rs]
        dims = [final_mean(r.metrics["message_active_dims"]) for r in rs]
        ib = [final_mean(r.metrics["ib_loss"]) for r in rs]
        comm = VARIANTS[v][0]
        messages[v] = dict(label=VARIANT_LABELS[v], seeds=[r.seed for r in rs], ib_lambda=float(rs[0].hparams.ib_lambda),
                           message_dim=rs[0].config.message_dim,
                           message_bits=float(np.mean(bits)), message_bits_per_seed=bits if comm else None,
                           message_active_dims=float(np.mean(dims)),
                           ib_loss_final=float(np.mean(ib)), train_wall_s=[r.train_wall_s for r in rs],
                           note=None if comm else "sends nothing (the encoder's KL is not a message)")
    results, tables = {}, {}
    for world_name, heldout in (("default map", False), ("held-out random maps", True)):
        n_maps = preset.n_static if heldout else 1
        starts = preset.starts_per_map if heldout else preset.train.eval_episodes
        maps = heldout_worlds(preset.n_static) if heldout else default_worlds(preset.n_static)
        episode_worlds = repeat_worlds(maps, preset.starts_per_map) if heldout \
            else default_worlds(preset.train.eval_episodes)
        static = run_suite(maps, preset.train.env.n_stations, preset.static, fast_compile=preset.fast_compile)
        oracle_per_map = static[ORACLE].bound_true.astype(np.float64) if heldout \
            else np.array([static[ORACLE].bound_true.min()], np.float64)
        agents, extra = agent_rows(preset, runs, episode_worlds, n_maps)
        rows = {}
        for v, a in agents.items():
            row = summarise_agents(a["bounds"], oracle_per_map, heldout)
            m = messages[v]
            row.update(in_low_snr=a["in_low"], seeds=a["seeds"], message_bits=m["message_bits"],
                       shared_position=a["shared"], shared_position_per_seed=a["shared_per_seed"],
                       message_active_dims=m["message_active_dims"], wall_s=a["walls"],
                       wall_note=f"train {np.mean([w['train'] for w in a['walls']]):.0f}, "
                                 f"eval {np.mean([w['evaluate'] for w in a['walls']]):.1f}")
            rows[f"{VARIANT_LABELS[v]} ({len(a['seeds'])} seed{'s' if len(a['seeds']) > 1 else ''})"] = row
        for name, res in static.items():
            row = summarise_static(name, res, oracle_per_map, heldout)
            row["wall_note"] = f"{res.run_s:.2f} ({len(res.bound_true)} runs)"
            rows[name] = row
        for name in ("random policy (same starts)", "start geometry"):
            row = summarise_agents(extra[name][None], oracle_per_map, heldout, policy=False)
            row["in_low_snr"] = extra["_low"].get(name)
            rows[name] = row
        results[world_name] = dict(n_maps=n_maps, starts_per_map=starts, rows=rows,
                                   oracle_bound_m=oracle_per_map.tolist(),
                                   claim_iii=claim_iii(agents, static, heldout))
        tables[world_name] = rows
    md = "".join(table(f"{k} ({preset.name} preset)", v) for k, v in tables.items())
    md += ("\nwall (s): agents: training wall per seed (quick preset: the vmapped batch of seeds, compile "
           "included) and evaluation wall per seed (compile excluded); baselines: the whole vmapped batch of "
           "runs (compile excluded).\n")
    md += "\n### message size (end of training: mean over the last 10% of updates)\n\n"
    md += "| variant | ib_lambda | seeds | message bits | active dims (of d) | final L_IB |\n| --- | --- | --- | --- | --- | --- |\n"
    for v, m in messages.items():
        lam = f"{m['ib_lambda']:g}" if VARIANTS[v][0] else "- (no message)"
        md += (f"| {m['label']} | {lam} | {m['seeds']} | {m['message_bits']:.3f} | "
               f"{m['message_active_dims']:.1f} (of {m['message_dim']}) | {m['ib_loss_final']:.4f} |\n")
    md += "\n### claim (iii): final stations in low-SNR regions (noise rise > 3 dB)\n\n"
    md += "| world | method | fraction, mean | s.e. | over |\n| --- | --- | --- | --- | --- |\n"
    for world_name, w in results.items():
        for name, f in w["claim_iii"]["fractions"].items():
            md += f"| {world_name} | {name} | {f['mean']:.3f} | {f['se']:.3f} | {f['n']} {f['unit']}{'s' * (f['n'] != 1)} |\n"
    paired_rows = results["held-out random maps"]["claim_iii"]["paired_by_map"]
    md += "\n| held-out maps, paired by map | difference | s.e. | t | p |\n| --- | --- | --- | --- | --- |\n"
    for name, d in paired_rows.items():
        t = "" if d["t"] is None else f"{d['t']:.2f}"
        p = "" if d["p"] is None else f"{d['p']:.3g}"
        md += f"| {name} | {d['difference']:+.3f} | {d['standard_error']:.3f} | {t} | {p} |\n"
    result = dict(meta=cli.meta(preset, seeds_used=list(seeds)), worlds=results, messages=messages,
                  wall_s=time.perf_counter() - t0)
    plot(out / f"{NAME}.png", tables, f"Final error bounds ({preset.name} preset)")
    return cli.write_results(out, NAME, result, md, result["wall_s"])


if __name__ == "__main__":
    sys.exit(run_command(main))
