"""Compare generalist recipes on the 256 held-out maps from committed curve outputs.

Each recipe is a list of curve JSONs (one per seed; ``generalist_curves`` outputs, or the
session-23 screen JSONs of ``screen/``); its per-seed figure is the deployed policy's (the
parameters' moving average) mean ratio to the oracle after the last update. Seeds are the
unit: mean ± s.e. over seeds and Welch's test against ``general_fast``. Secondary: the
seeds' mean ratio per map, paired by map against sense and search and against
``general_fast``'s seeds' mean per map.

Usage (from the repository root):
    PYTHONPATH=. python docs/figures/generalization/curves/compare_recipes.py > docs/figures/generalization/curves/compare_recipes.md
"""

import json
from pathlib import Path

import numpy as np

from experiments import stats

HERE = Path(__file__).parent


def final_ratios(path: Path) -> np.ndarray:
    """The deployed policy's per-map ratios after the last update of one seed's curve."""
    d = json.loads(path.read_text())
    if "curves" in d:  # generalist_curves output, one seed
        (curve,) = d["curves"]
        return np.asarray(curve["points"][-1]["average"]["ratios"], np.float64)
    return np.asarray(d["points"][-1]["avg_ratios"], np.float64)  # the session-23 screen


def search_ratios() -> np.ndarray:
    d = json.loads((HERE / "general_fast_s2" / "generalist_curves_general_fast.json").read_text())
    return np.asarray(d["search_ratios"], np.float64)


RECIPES = {
    "general_fast (1,200 updates)": [HERE / "screen" / "general_fast_s0.json", HERE / "screen" / "general_fast_s1.json",
                                     HERE / "general_fast_s2" / "generalist_curves_general_fast.json"],
    "general_final (terminal bonus, 1,200 updates)": [
        HERE / f"general_final_s{s}" / "generalist_curves_general_final.json" for s in (0, 1, 2)],
    "general_long (2,400 updates)": [HERE / "general_fast_2400_s0" / "generalist_curves_general_fast.json",
                                     HERE / "general_long_s1" / "generalist_curves_general_long.json",
                                     HERE / "general_long_s2" / "generalist_curves_general_long.json"],
    "general_long_final (2,400 updates, terminal bonus)": [
        HERE / f"general_long_final_s{s}" / "generalist_curves_general_long_final.json" for s in range(5)],
    "general_long_final_decay (the same, rate annealed over the second half)": [
        HERE / f"general_long_final_decay_s{s}" / "generalist_curves_general_long_final_decay.json" for s in (0, 1, 2)],
    "general_long_final, naive agents (no message)": [
        HERE / f"general_long_final_naive_s{s}" / "generalist_curves_general_long_final_naive.json" for s in (0, 1, 2)],
    "general_lean (general_long_final on 96 episodes per update)": [
        HERE / f"general_lean_s{s}" / "generalist_curves_general_lean.json" for s in (0, 1, 2)],
}
# Pairs of recipes compared by Welch's test over seeds below the table (the later recipe minus the earlier).
PAIRS = [("general_long (2,400 updates)", "general_long_final (2,400 updates, terminal bonus)"),
         ("general_long_final (2,400 updates, terminal bonus)",
          "general_long_final_decay (the same, rate annealed over the second half)"),
         ("general_long_final, naive agents (no message)", "general_long_final (2,400 updates, terminal bonus)"),
         ("general_long_final (2,400 updates, terminal bonus)", "general_lean (general_long_final on 96 episodes per update)")]


def main() -> None:
    ss = search_ratios()
    rows, per_map = {}, {}
    for name, paths in RECIPES.items():
        paths = [p for p in paths if p.exists()]
        if not paths:
            continue
        r = np.stack([final_ratios(p) for p in paths])  # [seeds, maps]
        rows[name] = r.mean(1)
        per_map[name] = r.mean(0)
    ref = "general_fast (1,200 updates)"
    print("| recipe | seeds | ratio per seed | mean ± s.e. (seeds) | minus general_fast, Welch (seeds) | "
          "seeds' mean per map: median, 90th pct | minus sense and search, paired by map | "
          "minus general_fast, paired by map |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, r in rows.items():
        w = stats.welch(r, rows[ref])
        p_ss = stats.paired(per_map[name], ss)
        p_ref = stats.paired(per_map[name], per_map[ref])
        welch = "" if name == ref or w["p"] is None else f"{w['difference']:+.3f} ± {w['standard_error']:.3f} (p = {w['p']:.2g})"
        paired_ref = "" if name == ref else f"{p_ref['difference']:+.3f} ± {p_ref['standard_error']:.3f} (p = {p_ref['p']:.2g})"
        print(f"| {name} | {r.size} | {', '.join(f'{x:.3f}' for x in r)} | {r.mean():.3f} ± {stats.standard_error(r):.3f} | "
              f"{welch} | {np.median(per_map[name]):.3f}, {np.percentile(per_map[name], 90):.3f} | "
              f"{p_ss['difference']:+.3f} ± {p_ss['standard_error']:.3f} (p = {p_ss['p']:.2g}) | {paired_ref} |")
    print(f"\nsense and search on the same maps: {ss.mean():.3f}; 256 maps; the paired-by-map columns ignore "
          "the spread between seeds (secondary).")
    against_table(per_map)
    fresh_maps()
    for a, b in PAIRS:
        if a in rows and b in rows:
            w = stats.welch(rows[b], rows[a])
            p = stats.paired(per_map[b], per_map[a])
            print(f"\n{b} minus {a}: {w['difference']:+.3f} ± {w['standard_error']:.3f}, Welch p = {w['p']:.2g} "
                  f"({rows[b].size} + {rows[a].size} seeds); paired by map {p['difference']:+.3f} ± "
                  f"{p['standard_error']:.3f} (p = {p['p']:.2g}, secondary)")


def against_table(per_map: dict) -> None:
    """The best recipe's seeds' mean ratio per map minus every method of the committed
    generalization table (docs/figures/generalization/generalization.json), paired by map; the
    table's oracle must be the curves' (the same maps)."""
    table = json.loads((HERE.parent / "generalization.json").read_text())
    curve = json.loads((HERE / "general_fast_s2" / "generalist_curves_general_fast.json").read_text())
    if not np.allclose(table["oracle_bound_m"], curve["oracle_bound_m"], rtol=1e-4):
        raise SystemExit("the committed table was scored on other maps or another oracle")
    name = min(per_map, key=lambda n: per_map[n].mean())
    print(f"\n{name}, the seeds' mean ratio per map ({per_map[name].mean():.3f}), minus each method of "
          "generalization.json, paired by map (256 maps):\n")
    print("| method | its ratio | difference ± s.e. (p) | below by > 2 s.e. |")
    print("| --- | --- | --- | --- |")
    for method, m in table["methods"].items():
        if method.startswith("gradient (true world"):
            continue
        q = stats.paired(per_map[name], np.asarray(m["ratios"], np.float64))
        below = q["difference"] + 2 * q["standard_error"] < 0
        print(f"| {method} | {m['ratio_mean']:.3f} | {q['difference']:+.3f} ± {q['standard_error']:.3f} "
              f"(p = {q['p']:.2g}) | {'yes' if below else 'no'} |")


FRESH = {  # recipe -> (curve JSONs on the held-out chain 777, the same trainings scored on chain 9001)
    "general_long_final": (
        RECIPES["general_long_final (2,400 updates, terminal bonus)"],
        [HERE / f"general_long_final_fresh9001_s{s}" / "generalist_curves_general_long_final.json" for s in (0, 1, 2)]
        + [HERE / "general_long_final_fresh9001_s34" / "generalist_curves_general_long_final.json"]),
    "general_long_final_decay": (
        RECIPES["general_long_final_decay (the same, rate annealed over the second half)"],
        [HERE / "general_long_final_decay_fresh9001" / "generalist_curves_general_long_final_decay.json"]),
    "general_long_final, naive agents": (
        RECIPES["general_long_final, naive agents (no message)"],
        [HERE / "general_long_final_naive_fresh9001" / "generalist_curves_general_long_final_naive.json"]),
    "general_lean": (
        RECIPES["general_lean (general_long_final on 96 episodes per update)"],
        [HERE / "general_lean_fresh9001" / "generalist_curves_general_lean.json"]),
}
# Pairs compared by Welch's test over seeds on chain 9001 (the later minus the earlier).
FRESH_PAIRS = [("general_long_final", "general_long_final_decay"),
               ("general_long_final, naive agents", "general_long_final"),
               ("general_long_final", "general_lean")]


def _curves(paths, chain: int) -> dict:
    """seed -> (curve, the output's sense and search ratios) over the outputs that exist, all on ``chain``."""
    out = {}
    for path in paths:
        if path.exists():
            r = json.loads(path.read_text())
            assert r.get("heldout_map_seed", 777) == chain, path
            out.update({c["seed"]: (c, np.asarray(r["search_ratios"], np.float64)) for c in r["curves"]})
    return out


def fresh_maps() -> None:
    """The same trainings (seed, program and schedule) scored on 256 maps of another key chain
    (``generalist_curves --maps-seed 9001``, or ``--rescore`` of the policies saved after the
    chain-777 run: their own oracle and sense and search): the check that a recipe picked on
    the 777 maps keeps its figure on maps nobody chose it on."""
    per_seed = {}
    for name, (paths_777, paths_9001) in FRESH.items():
        a, b = _curves(paths_777, 777), _curves(paths_9001, 9001)
        seeds = sorted(set(a) & set(b))
        if not seeds:
            continue
        print(f"\n{name} on fresh maps (key chain 9001, 256 maps), the same trainings as on chain 777:\n")
        print("| seed | training metric equal | ratio on 777 | ratio on 9001 (± s.e.) | median, p90 on 9001 | "
              "sense and search on 9001 | minus sense and search on 9001, paired by map |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        fresh = []
        for seed in seeds:
            (ca, _), (cb, search) = a[seed], b[seed]
            metric = {p["update"]: p["train_final_bound_m"] for p in ca["points"]}
            same = all(metric.get(p["update"]) == p["train_final_bound_m"] for p in cb["points"])
            r = np.asarray(cb["points"][-1]["average"]["ratios"], np.float64)
            q = stats.paired(r, search)
            fresh.append(r.mean())
            r777 = np.asarray(ca["points"][-1]["average"]["ratios"], np.float64).mean()
            print(f"| {seed} | {'yes' if same else 'no'} | {r777:.3f} | {r.mean():.3f} ± "
                  f"{stats.standard_error(r):.3f} | {np.median(r):.3f}, {np.percentile(r, 90):.3f} | {search.mean():.3f} | "
                  f"{q['difference']:+.3f} ± {q['standard_error']:.3f} (p = {q['p']:.2g}) |")
        fresh = per_seed[name] = np.asarray(fresh)
        print(f"\nover seeds (n = {fresh.size}) on chain 9001: {fresh.mean():.3f} ± {stats.standard_error(fresh):.3f}")
    for a, b in FRESH_PAIRS:
        if a in per_seed and b in per_seed:
            w = stats.welch(per_seed[b], per_seed[a])
            print(f"\non chain 9001, {b} minus {a}: {w['difference']:+.3f} ± {w['standard_error']:.3f}, Welch p = "
                  f"{w['p']:.2g} ({per_seed[b].size} + {per_seed[a].size} seeds)")


if __name__ == "__main__":
    main()
