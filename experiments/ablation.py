"""Ablation of the trainer's departures from the paper: each one alone against the paper's
literal choice, several seeds, the greedy policy's final bound with its standard error.

    python -m experiments.ablation --training smoke --out DIR [--seeds 0 1 2]
    python -m experiments.ablation --training paper --runs runs --out DIR --variants "one-step target"
    python -m experiments.ablation ... --variants "all four literal" "literal policy loss" "literal networks" \
        --against "literal policy loss" "literal networks"

Variants (one change each against the default trainer, ``dpdjax.config`` presets):

* ``one-step target``: ``td_lambda = 0``, the one-step target r + gamma E_pi Q_tot(s') of
  eq. 20 (with the expected next value; the default is TD(lambda = 0.8)).
* ``eq. 25 advantage``: ``advantage = "eq25"``, the paper's counterfactual advantage alone
  (the default adds the TD(lambda) error of the joint value).
* ``no ratio clip``: ``clip_eps = 1e6`` (the plain policy gradient of eq. 24 on the two epochs
  of minibatches; the default clips the ratio at 0.2).
* ``no entropy bonus``: ``ent_coef = 0``.
* ``no dueling head``: ``dueling = False`` (plain Q outputs).
* ``decoder sees history``: ``decoder_input = "history"``: the IB decoder q(a^v | m, rho^v)
  reads the vice station's recurrent state (the paper's rho^v) instead of its observation.
* ``all four literal``: the four departures that no single-variant row separates from the
  default (the ratio clip, the entropy bonus, the dueling head, the observation-only decoder)
  replaced by the paper's choices together, to test them as a set; ``literal policy loss``
  (no clip and no entropy bonus) and ``literal networks`` (plain Q and the decoder on the
  history) split that set in two.

Every variant trains the same seeds (``PRNGKey(seed)``), one compile per TrainConfig (variants
that differ only in HParams share it), and is scored by the greedy policy on the fixed evaluation
starts of the default map (``dpdjax.evaluation.evaluate``, ``eval_episodes`` starts): per seed
the mean final-step bound. Seeds are the unit: mean, standard error, and Welch's t-test of each
variant against the default (:func:`experiments.stats.welch`); a difference with p >= 0.05 is
reported as not separated; ``--against VARIANT ...`` also tests every variant against each of
those (``vs_against[VARIANT]``), e.g. the literal set against its halves. The training rollouts'
final return (mean over the last 10% of updates) is listed beside it.

Without ``--runs`` each pair trains in memory (``make_train``). With ``--runs RUNS`` each pair is
a checkpointed run directory (:func:`experiments.runs.train_run_dir`: resumed after a kill, reused
when finished), ``RUNS/<preset>_comm_s<seed>`` for the default (the directory
``python -m dpdjax.train --preset <preset> --seed <seed> --out RUNS/<preset>_comm_s<seed>`` writes,
so the retrained paper preset's runs are the default's) and
``RUNS/<preset>_ablation_<variant>_s<seed>`` for the others; the greedy bound is the run's
summary.json ``final_bound_m`` (the same ``evaluate`` on the same starts).

Writes DIR/ablation.json, DIR/ablation.md and DIR/ablation.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

import jax
import numpy as np

from dpdjax.cliutil import INT32_SEED, OneLineParser, ranged, run_command
from dpdjax.config import PRESETS, HParams, TrainConfig, config_to_dict, hparams_to_dict
from dpdjax.evaluation import evaluate
from dpdjax.runio import metrics_arrays, read_run
from dpdjax.plotting import new_figure
from dpdjax.timing import timed
from dpdjax.train import make_train
from experiments import cli, stats
from experiments.runs import train_run_dir

NAME = "ablation"
DEFAULT = "default"
# variant -> (TrainConfig overrides, HParams overrides, the paper's literal choice it restores)
ABLATIONS: Dict[str, Tuple[dict, dict, str]] = {
    DEFAULT: ({}, {}, "the trainer as shipped"),
    "one-step target": ({}, {"td_lambda": 0.0}, "eq. 20 one-step TD target"),
    "eq. 25 advantage": ({"advantage": "eq25"}, {}, "eq. 25 counterfactual advantage alone"),
    "no ratio clip": ({}, {"clip_eps": 1e6}, "unclipped policy gradient (eq. 24)"),
    "no entropy bonus": ({}, {"ent_coef": 0.0}, "no entropy term"),
    "no dueling head": ({"dueling": False}, {}, "plain Q outputs"),
    "decoder sees history": ({"decoder_input": "history"}, {}, "q(a^v given m, rho^v): the recurrent state"),
    "all four literal": ({"dueling": False, "decoder_input": "history"}, {"clip_eps": 1e6, "ent_coef": 0.0},
                         "no clip, no entropy bonus, plain Q and the decoder on rho^v at once"),
    "literal policy loss": ({}, {"clip_eps": 1e6, "ent_coef": 0.0}, "no clip and no entropy bonus at once"),
    "literal networks": ({"dueling": False, "decoder_input": "history"}, {},
                         "plain Q and the decoder on rho^v at once"),
}


def groups(base: TrainConfig, names=tuple(ABLATIONS)) -> List[Tuple[TrainConfig, List[str]]]:
    """The variants ``names`` grouped by TrainConfig (those differing only in HParams share a
    compile), in the order of :data:`ABLATIONS`."""
    out: Dict[str, Tuple[TrainConfig, List[str]]] = {}
    for name in [n for n in ABLATIONS if n in names]:
        cfg_over = ABLATIONS[name][0]
        config = dataclasses.replace(base, **cfg_over)
        key = repr(config)
        out.setdefault(key, (config, []))[1].append(name)
    return list(out.values())


def train_and_score(config: TrainConfig, hps: List[HParams], seeds: List[int], fast: bool):
    """Train every (HParams, seed) pair with one compiled program (HParams and the key are its
    arguments), then evaluate each greedily. Returns [len(hps), len(seeds)] arrays of the greedy
    policy's final bound (m) and the final training return, and the walls.

    The pairs run one after another rather than vmapped: on this machine's XLA CPU runtime the
    vmapped smoke-size training (12 pairs) stalled with every thread idle, while the same
    program one pair at a time runs at the same total cost.
    """
    bounds, returns = [], []
    walls = dict(train_compile_s=0.0, train_s=0.0, evaluate_s=0.0)
    for h in hps:
        for s in seeds:
            (runner, metrics), c_s, r_s = timed(("ablation-train", config), make_train(config),
                                                (jax.random.PRNGKey(s), h), fast=fast)
            walls["train_compile_s"] += c_s
            walls["train_s"] += r_s
            t0 = time.perf_counter()
            greedy, _ = evaluate(config, runner.policy)
            bounds.append(float(np.asarray(greedy.bounds[-1], np.float64).mean()))
            walls["evaluate_s"] += time.perf_counter() - t0
            returns.append(stats.final_mean(np.asarray(metrics["episode_return"])))
            print(f"  advantage={config.advantage} dueling={config.dueling} decoder_input={config.decoder_input} "
                  f"td_lambda={h.td_lambda:g} clip_eps={h.clip_eps:g} ent_coef={h.ent_coef:g} seed {s}: "
                  f"greedy final bound {bounds[-1]:.3f} m", flush=True)
    shape = (len(hps), len(seeds))
    return np.array(bounds).reshape(shape), np.array(returns).reshape(shape), walls


def run_dir(runs: Path, training: str, name: str, seed: int) -> Path:
    """The run directory of one (variant, seed) pair under ``runs`` (see the module docstring)."""
    if name == DEFAULT:
        return Path(runs) / f"{training}_comm_s{seed}"
    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_")
    return Path(runs) / f"{training}_ablation_{slug}_s{seed}"


def train_and_score_runs(config: TrainConfig, hps: List[HParams], names: List[str], seeds: List[int],
                         runs: Path, training: str):
    """:func:`train_and_score` through checkpointed run directories (trained, resumed or reused)."""
    bounds, returns = [], []
    walls = dict(train_s=0.0)
    for h, name in zip(hps, names):
        for s in seeds:
            d = run_dir(runs, training, name, s)
            print(f"  {name} seed {s}: {d}", flush=True)
            train_run_dir(d, config, h, s, preset=training)
            run = read_run(str(d))
            bounds.append(float(run.summary["final_bound_m"]))
            returns.append(stats.final_mean(metrics_arrays(run.metrics)["episode_return"]))
            walls["train_s"] += float(run.summary["wall_time_s"])
            print(f"  {name} seed {s}: greedy final bound {bounds[-1]:.3f} m", flush=True)
    shape = (len(hps), len(seeds))
    return np.array(bounds).reshape(shape), np.array(returns).reshape(shape), walls


def verdict(w: dict) -> str:
    """How the variant compares with the default at 5% (lower bound is better)."""
    if w["p"] is None:
        return "no spread"
    if not w["significant"]:
        return "not separated"
    return "literal choice worse" if w["difference"] > 0 else "literal choice better"


def plot(path: Path, rows: dict, title: str) -> None:
    fig = new_figure(figsize=(7.5, 4.5))
    ax = fig.subplots()
    names = list(rows)
    y = np.arange(len(names))
    for i, n in enumerate(names):
        r = rows[n]
        ax.errorbar(r["final_bound_m"]["mean"], i, xerr=r["final_bound_m"]["se"], fmt="o", color=f"C{i}", capsize=3)
        ax.plot(r["final_bound_m"]["per_seed"], [i] * len(r["final_bound_m"]["per_seed"]), "x", color=f"C{i}",
                ms=4, alpha=0.6)
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("greedy final bound (m): mean ± s.e. over seeds (x: seeds)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _versus(w) -> Tuple[str, str, str]:
    """(difference ± s.e., t, p) of a Welch result for a table cell; blanks where absent."""
    diff = "" if w is None else f"{w['difference']:+.3f} ± {w['standard_error']:.3f}"
    t = "" if w is None or w["t"] is None else f"{w['t']:.2f}"
    p = "" if w is None or w["p"] is None else f"{w['p']:.3f}"
    return diff, t, p


def table(rows: dict, training: str, seeds: List[int], episodes: int, against: List[str] = ()) -> str:
    extra = "".join(f" vs {a} (m), p |" for a in against)
    lines = [f"### Ablation ({training} preset; {len(seeds)} seeds {seeds}; greedy, {episodes} fixed starts)", "",
             "| variant | restores | final bound (m), mean ± s.e. | vs default (m) | Welch t | p | verdict | "
             "training return, mean ± s.e. |" + extra,
             "| --- | --- | --- | --- | --- | --- | --- | --- |" + " --- |" * len(against)]
    for name, r in rows.items():
        b, g = r["final_bound_m"], r["training_return"]
        diff, t, p = _versus(r.get("vs_default"))
        cell = ""
        for a in against:
            d2, _, p2 = _versus(r.get("vs_against", {}).get(a))
            cell += f" {d2}, p = {p2} |" if d2 and p2 else f" {d2} |"
        lines.append(f"| {name} | {r['restores']} | {b['mean']:.3f} ± {b['se']:.3f} | {diff} | {t} | {p} | "
                     f"{r.get('verdict', '')} | {g['mean']:.2f} ± {g['se']:.2f} |" + cell)
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--training", choices=sorted(PRESETS), default="smoke", help="training preset")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--seeds", type=ranged(int, *INT32_SEED), nargs="+", default=[0, 1, 2], help="training seeds")
    p.add_argument("--variants", nargs="+", choices=list(ABLATIONS), default=list(ABLATIONS),
                   help="variants to run (the default is always run)")
    p.add_argument("--runs", default=None,
                   help="train each (variant, seed) into a checkpointed run directory under RUNS (resumable; "
                        "the default reuses RUNS/<preset>_comm_s<seed>)")
    p.add_argument("--against", nargs="+", choices=list(ABLATIONS)[1:], default=[],
                   help="also test every other variant against each of these (Welch, seeds as the unit)")
    p.add_argument("--fast-compile", action="store_true",
                   help="XLA backend optimisation level 0 (tests; timings not for reporting)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    preset = PRESETS[args.training]
    seeds = list(args.seeds)
    t0 = time.perf_counter()
    scored, walls = {}, {}
    chosen = [n for n in ABLATIONS if n == DEFAULT or n in args.variants]
    for a in args.against:
        if a not in chosen:
            p.error(f"--against: {a!r} must be one of the --variants")
    for config, names in groups(preset.config, chosen):
        hps = [preset.hparams.replace(**ABLATIONS[n][1]) for n in names]
        if args.runs is None:
            b, g, w = train_and_score(config, hps, seeds, args.fast_compile)
        else:
            b, g, w = train_and_score_runs(config, hps, names, seeds, Path(args.runs), args.training)
        for i, n in enumerate(names):
            scored[n] = (b[i], g[i], config, hps[i])
        walls[" + ".join(names)] = w
    base_b = scored[DEFAULT][0]
    rows = {}
    for name in chosen:
        b, g, config, hp = scored[name]
        row = dict(restores=ABLATIONS[name][2], final_bound_m=dict(stats.mean_se(b), per_seed=b.tolist()),
                   training_return=dict(stats.mean_se(g), per_seed=g.tolist()),
                   config_overrides=ABLATIONS[name][0], hparams_overrides=ABLATIONS[name][1])
        if name != DEFAULT:
            row["vs_default"] = stats.welch(b, base_b)
            row["verdict"] = verdict(row["vs_default"])
        rows[name] = row
    for a in args.against:
        for name in chosen:
            if name != a:
                rows[name].setdefault("vs_against", {})[a] = stats.welch(scored[name][0], scored[a][0])
    result = dict(training_preset=args.training, seeds=seeds, eval_episodes=preset.config.eval_episodes,
                  train_config=config_to_dict(preset.config), hparams=hparams_to_dict(preset.hparams),
                  rows=rows, against=args.against, fast_compile=args.fast_compile, runs=args.runs, jax=jax.__version__, device=str(jax.devices()[0]),
                  wall_s=dict(groups=walls, total=time.perf_counter() - t0),
                  definition="per seed: mean final-step bound of the greedy policy over the fixed evaluation "
                             "starts of the default map; vs_default: Welch's t-test over seeds, variant minus "
                             "default (positive: the literal choice ends with a larger bound)")
    md = table(rows, args.training, seeds, preset.config.eval_episodes, args.against)
    plot(out / f"{NAME}.png", rows, f"Ablation ({args.training} preset, {len(seeds)} seeds)")
    return cli.write_results(out, NAME, result, md, result["wall_s"]["total"])


if __name__ == "__main__":
    sys.exit(run_command(main))
