"""Score parameter averages of train_window.py's runs on held-out maps (greedy, 256 maps).

    PYTHONPATH=. python docs/figures/generalization/averaging/score_window.py --run runs/avg \
        --out docs/figures/generalization/averaging

Candidates per seed, all from the same training: the preset's deployed policy (the moving
average with rho 0.97, as trained), the last update's parameters, exponential averages with
other rates (started from the preset's average at the window's start; the rate 0.97 recomputed
this way is checked against the trained one), and uniform averages of the last K updates.
Scored on two key chains of held-out maps: 9001 (the validation chain: pick an average on it)
and 777 (the experiment's chain: report the pick there), each map's ratio to the oracle that
the committed outputs hold for those maps; one committed policy is rescored first to check
the pipeline against its committed figure.

Then checkpoint selection: the preset's average (rho 0.97, recomputed from the window) every
SNAP updates over the window, each scored on both chains; per seed the snapshot with the lowest
mean ratio on the validation chain 9001 (or, needing no oracle, the lowest mean final bound
there) is reported on chain 777, beside the last snapshot (what training deploys) and the best
snapshot on 777 itself (an optimistic limit, not a result).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from dpdjax.config import PRESETS
from dpdjax.env import EnvParams
from dpdjax.evaluation import evaluate, heldout_worlds
from dpdjax.train import init_runner, make_components
from experiments import stats
from experiments.runs import load_policy

ROOT = Path("docs/figures/generalization")
ORACLES = {777: ROOT / "generalization.json",
           9001: ROOT / "curves/general_long_final_fresh9001_s0/generalist_curves_general_long_final.json"}
CHECK = (ROOT / "curves/general_long_final_fresh9001_s0/generalist_curves_general_long_final.json", 0,
         {777: 1.098, 9001: 1.111})  # a former seed-0 policy and its committed ratios (3 decimals)
RATES = (0.97, 0.98, 0.99, 0.995)
LAST = (100, 200, 400, 800)
SNAP = 25


def valid(name: str, window: int) -> bool:
    """Whether candidate ``name`` is what it says with ``window`` saved updates: a mean of the
    last k needs k of them, an average with rate rho may keep at most 5% of its start."""
    if name.startswith("mean of last "):
        return int(name.rsplit(" ", 1)[1]) <= window
    if name.startswith("rho "):
        return float(name[4:]) ** window <= 0.05
    return True


def candidates(run: Path, treedef):
    z = np.load(run / "window.npz")
    n = len([k for k in z.files if k.startswith("p_")])
    window = [z[f"w{i}"] for i in range(n)]  # [seeds, W, ...]
    start, end, final = ([z[f"{p}{i}"] for i in range(n)] for p in ("a0_", "aend_", "p_"))
    W = window[0].shape[1]
    out = {"preset (rho 0.97, trained)": end, "last update": final}
    snaps = []
    for rho in (r for r in RATES if r == RATES[0] or valid(f"rho {r}", W)):  # the first: the recheck, snapshots
        avg = [x.astype(np.float64) for x in start]
        for t in range(W):
            avg = [rho * a + (1 - rho) * w[:, t] for a, w in zip(avg, window)]
            if rho == RATES[0] and (t + 1) % SNAP == 0:  # the preset's average, every SNAP updates
                snaps.append([a.astype(np.float32) for a in avg])
        out[f"rho {rho}"] = [a.astype(np.float32) for a in avg]
    for k in (k for k in LAST if valid(f"mean of last {k}", W)):
        out[f"mean of last {k}"] = [w[:, -k:].mean(1) for w in window]
    seeds = json.loads((run / "progress.json").read_text())["seeds"]
    unflat = lambda leaves, s: jax.tree_util.tree_unflatten(treedef, [x[s] for x in leaves])
    return (seeds, {name: [unflat(v, s) for s in range(len(seeds))] for name, v in out.items()}, (end, out["rho 0.97"]),
            [[unflat(v, s) for s in range(len(seeds))] for v in snaps])


def render(r: dict) -> str:
    """averages.md from averages.json."""
    seeds = ", ".join(map(str, r["seeds"]))
    program = "the tracker's sums recomputed (the former program)" if r.get("former") else "the stored tracker sums"
    lines = [f"Parameter averages of one training per seed (`general`, seeds {seeds} vmapped in one program, "
             f"{program}), greedy on 256 held-out maps; ratio to the per-map oracle, per seed and "
             f"the mean ± standard error over seeds (n = {len(r['seeds'])}).", "",
             "| policy | chain 9001 (validation) per seed | mean ± s.e. | chain 777 (the experiment's) per seed | mean ± s.e. |",
             "| --- | --- | --- | --- | --- |"]
    W = r.get("window", len(r["selection"]["snapshot_updates"]) * SNAP)
    for name, row in r["rows"].items():
        if not valid(name, W):  # scored by an earlier version of this script
            continue
        cells = []
        for c in ("9001", "777"):
            v = row[c]
            cells += [", ".join(f"{x:.3f}" for x in v["per_seed"]), f"{v['mean']:.3f} ± {v['se_seeds']:.3f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    sel = r["selection"]
    fmt = lambda xs: ", ".join(f"{x:.3f}" for x in xs) + f" (mean {np.mean(xs):.3f})"
    lines += ["", f"Checkpoint selection among the rho-0.97 average every {SNAP} updates of the last "
              f"{len(sel['snapshot_updates']) * SNAP} (chain 777 ratios per seed):",
              f"- the last one (what training deploys): {fmt(sel['last_777'])}",
              f"- picked by the mean ratio on chain 9001 (updates {sel['picked_by_ratio_9001']['updates']}): "
              f"{fmt(sel['picked_by_ratio_9001']['ratio_777'])}",
              f"- picked by the mean final bound on chain 9001, no oracle needed (updates "
              f"{sel['picked_by_bound_9001']['updates']}): {fmt(sel['picked_by_bound_9001']['ratio_777'])}",
              f"- the best on chain 777 itself (an optimistic limit, not a result): {fmt(sel['best_on_777'])}",
              "", f"Pipeline check: the committed seed-0 policy rescored {r['check']['rescored']} "
              f"against its committed {r['check']['committed']}; the rho-0.97 average recomputed from the window "
              f"is the trained one to {r['rho_097_recomputed_max_abs_diff']:.1e} (max |diff| over parameters)."]
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--render-only", action="store_true", help="rewrite OUT/averages.md from OUT/averages.json")
    a = p.parse_args()
    if a.render_only:
        (a.out / "averages.md").write_text(render(json.loads((a.out / "averages.json").read_text())))
        return
    cfg = dataclasses.replace(PRESETS["general"].config, eval_episodes=256)
    treedef = jax.tree_util.tree_structure(init_runner(make_components(cfg), jax.random.PRNGKey(0),
                                                       PRESETS["general"].hparams).params)
    run_eval = jax.jit(lambda params, world, key: evaluate(cfg, params, EnvParams(world=world), key)[0].bounds[-1])
    key = jax.random.PRNGKey(cfg.eval_seed)
    chains = {}
    for chain, path in ORACLES.items():
        oracle = np.asarray(json.loads(path.read_text())["oracle_bound_m"], np.float64)
        chains[chain] = (heldout_worlds(256, **cfg.map_kwargs, seed=chain), oracle)
    score = lambda params, chain: np.asarray(run_eval(params, chains[chain][0], key), np.float64) / chains[chain][1]
    _, check_params = load_policy(*CHECK[:2])
    check = {c: float(score(check_params, c).mean()) for c in chains}
    print("pipeline check (committed):", {c: (round(v, 4), CHECK[2][c]) for c, v in check.items()}, flush=True)
    assert all(abs(check[c] - CHECK[2][c]) < 6e-4 for c in chains), check
    seeds, cands, (end, rec), snaps = candidates(a.run, treedef)
    rec_err = max(float(np.max(np.abs(x - y))) for x, y in zip(end, rec))
    print("rho 0.97 recomputed vs trained: max |diff|", rec_err, flush=True)
    rows = {}
    for name, per_seed in cands.items():
        ratios = {c: np.stack([score(p_, c) for p_ in per_seed]) for c in chains}  # [seeds, maps]
        rows[name] = {str(c): dict(per_seed=r.mean(1).tolist(), mean=float(r.mean()),
                                   se_seeds=stats.standard_error(r.mean(1)), per_map_mean=r.mean(0).tolist())
                      for c, r in ratios.items()}
        print(name, {c: [round(x, 3) for x in v["per_seed"]] for c, v in rows[name].items()}, flush=True)
    window_start = json.loads((a.run / "progress.json").read_text())["window_start"]
    snap_updates = [window_start + SNAP * (i + 1) for i in range(len(snaps))]
    ratio = {c: np.array([[score(p_, c).mean() for p_ in per_seed] for per_seed in snaps]) for c in chains}  # [snaps, seeds]
    bound = np.array([[float(np.mean(np.asarray(run_eval(p_, chains[9001][0], key)))) for p_ in per_seed]
                      for per_seed in snaps])
    pick_ratio, pick_bound = ratio[9001].argmin(0), bound.argmin(0)
    idx = np.arange(len(seeds))
    selection = dict(snapshot_updates=snap_updates, ratio={str(c): r.tolist() for c, r in ratio.items()},
                     bound_9001_m=bound.tolist(),
                     picked_by_ratio_9001=dict(updates=[snap_updates[i] for i in pick_ratio],
                                               ratio_777=ratio[777][pick_ratio, idx].tolist()),
                     picked_by_bound_9001=dict(updates=[snap_updates[i] for i in pick_bound],
                                               ratio_777=ratio[777][pick_bound, idx].tolist()),
                     last_777=ratio[777][-1].tolist(), best_on_777=ratio[777].min(0).tolist())
    for k in ("picked_by_ratio_9001", "picked_by_bound_9001"):
        print(k, selection[k], flush=True)
    print("last", selection["last_777"], "best on 777 itself", selection["best_on_777"], flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    result = dict(run=str(a.run), seeds=seeds, former=json.loads((a.run / "progress.json").read_text()).get("former", False), check=dict(policy=str(CHECK[0]), seed=CHECK[1], committed=CHECK[2],
                                                           rescored=check),
                  rho_097_recomputed_max_abs_diff=rec_err, rows=rows, selection=selection)
    (a.out / "averages.json").write_text(json.dumps(result, indent=1))
    (a.out / "averages.md").write_text(render(result))


if __name__ == "__main__":
    main()
