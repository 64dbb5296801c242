"""DPD against two-step location, per location system: RMSE against SNR on the same data, with
the bound, and the SNR at which each estimator leaves the bound (issue 18, item 4).

    python -m experiments.dpd_vs_two_step --preset {quick,paper} --out DIR

The paper's premise: direct position determination (one search over the position on all the
stations' data) outperforms two-step methods (per-station measurements, then a fix) at low SNR.
For each system of :mod:`dpdjax.systems`, on one fixed free-space geometry (:data:`STATIONS`, four
stations around the emitter at 1.9-3.2 km, unit gains with fixed phases, arrays broadside to the
emitter, the default 32 bins x 8 snapshots x 2 elements, equal noise at every station) and the
same Monte-Carlo draws for both estimators:

=================  ===========================================  =============================================
system             direct estimator (DPD)                       two-step estimator
=================  ===========================================  =============================================
dpd                eq. 14 grid + Newton                         TOA + direction-cosine fix
                   (:func:`dpdjax.estimator.estimate_from_       (:func:`dpdjax.two_step.estimate_toa_two_step`)
                   statistic`)
dpd_unknown_t0     joint (p, t0) ML                             TDOA: Chan-Ho + Gauss-Newton
                   (:func:`dpdjax.systems.estimate_unknown_t0`)  (:func:`dpdjax.two_step.estimate_tdoa_two_step`)
aoa                ML over p of the product of the per-station  bearing triangulation
                   Gaussian laws (:func:`dpdjax.systems.         (:func:`dpdjax.two_step.estimate_aoa_two_step`)
                   estimate_aoa_direct`)
=================  ===========================================  =============================================

and the bound ``dpdjax.systems.error_bound(scenario, system)``. SNR is per element per bin,
|b|^2 / sigma^2 (the integration gain J K M is 27.1 dB on top). The unknown-t0 data carry
t0 = :data:`T0`. Both estimators search the same box, :data:`BOUNDS` (+-1 km around the emitter):
the DPD searches are confined to it, and the two-step fix is clipped to it (projection onto a box
that contains the emitter never increases the error, so this favours the two-step estimator).
Trial k uses the same PRNG key at every SNR (common random numbers: the noise draws scale with
sigma), so the curves are smooth in SNR; each point is still an ordinary Monte-Carlo RMSE.

Threshold rule (:func:`threshold`): with ratio(s) = RMSE(s) / bound(s) on the SNR grid, the
threshold of an estimator is the lowest grid SNR s* such that 1 / F <= ratio(s) <= F for every
grid SNR s >= s*, F = :data:`FACTOR` = 1.2 (both sides: at the lowest SNRs the RMSE is capped by
the search box and can fall below a bound larger than the box). It is also interpolated
linearly in dB between s* and the grid point below, on |log ratio| = log F. None when the ratio
is outside the band at the highest SNR; at the lowest grid SNR when it never leaves the band.
The gap of a system is threshold(two-step) - threshold(DPD) in dB: positive when DPD stays on
its bound down to a lower SNR (the premise holds).

Writes DIR/results.json, DIR/table.md and DIR/rmse_vs_snr.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
import time
from pathlib import Path
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import numpy as np

import dpdjax.estimator as estimator
import dpdjax.systems as systems
import dpdjax.two_step as two_step
from dpdjax.cliutil import OneLineParser, run_command
from dpdjax.physics import Scenario, make_scenario, sample_statistic
from dpdjax.plotting import new_figure
from dpdjax.runio import atomic_write_json, atomic_write_text

NAME = "dpd_vs_two_step"
STATIONS = ((2500.0, 300.0), (-1200.0, 2200.0), (-900.0, -2600.0), (1900.0, -1700.0))
"""Station positions, m: around the emitter at 2.35, 2.68, 2.55 and 1.90 km."""
EMITTER = (150.0, -80.0)
GAIN_PHASES = (0.3, 1.9, -2.2, 0.7)
"""Unit-modulus channel gains exp(i phase): SNR per element per bin = 1 / sigma^2 everywhere."""
BOUNDS = ((-850.0, 1150.0), (-1080.0, 920.0))
"""The search box of both estimators: +-1 km around the emitter, m."""
T0 = 1.234e-5
"""Transmit time of the unknown-t0 data, s (unknown to both of its estimators)."""
FACTOR = 1.2
"""Threshold band: an estimator is on its bound while 1 / FACTOR <= RMSE / bound <= FACTOR."""
ESTIMATORS = ("dpd", "two_step")
LABELS = {"dpd": {"dpd": "DPD (eq. 14)", "two_step": "two-step TOA + bearing"},
          "dpd_unknown_t0": {"dpd": "DPD, joint (p, t0)", "two_step": "two-step TDOA (Chan-Ho + GN)"},
          "aoa": {"dpd": "direct ML (product of station laws)", "two_step": "two-step bearing triangulation"}}


@dataclasses.dataclass(frozen=True)
class Preset:
    """What a preset fixes.

    Attributes:
      name: "quick" or "paper".
      snrs_db: SNR grid per element per bin, dB, strictly increasing.
      n_trials: Monte-Carlo trials per SNR (the same for every system and estimator).
      batch_size: trials vmapped together (memory and speed only; not the results).
      seed: PRNG seed of the trials.
    """

    name: str
    snrs_db: Tuple[float, ...]
    n_trials: int
    batch_size: int = 25
    seed: int = 0

    def __post_init__(self):
        s = np.asarray(self.snrs_db, float)
        if s.ndim != 1 or s.size < 2 or not np.all(np.isfinite(s)) or np.any(np.diff(s) <= 0):
            raise ValueError(f"snrs_db: must be at least 2 finite, strictly increasing values, got {self.snrs_db}")
        if int(self.n_trials) != self.n_trials or self.n_trials < 2:
            raise ValueError(f"n_trials: must be an integer >= 2, got {self.n_trials}")
        if int(self.batch_size) != self.batch_size or self.batch_size < 1:
            raise ValueError(f"batch_size: must be an integer >= 1, got {self.batch_size}")


PRESETS: Dict[str, Preset] = {p.name: p for p in (
    Preset(name="quick", snrs_db=(-20.0, -10.0, 0.0, 10.0, 20.0), n_trials=40, batch_size=20),
    Preset(name="paper", snrs_db=tuple(float(s) for s in range(-20, 21, 2)), n_trials=200),
)}


def scenario(noise_var) -> Scenario:
    """The experiment's scene with per-station noise variance ``noise_var`` [L] (1 / SNR)."""
    return make_scenario(stations=jnp.asarray(STATIONS), emitter=jnp.asarray(EMITTER),
                         gains=jnp.exp(1j * jnp.asarray(GAIN_PHASES)), noise_var=noise_var)


def estimates(system: str, key: jax.Array, sc: Scenario) -> jax.Array:
    """Both estimators of ``system`` on one draw of its data.  -> [2 (dpd, two-step), 2] m."""
    lo, hi = jnp.array([b[0] for b in BOUNDS]), jnp.array([b[1] for b in BOUNDS])
    if system == "aoa":
        z = systems.synthesize_aoa(key, sc)
        direct = systems.estimate_aoa_direct(z, sc, bounds=BOUNDS)
        fix = two_step.estimate_aoa_two_step(z, sc, bounds=BOUNDS)
    else:
        u, _ = sample_statistic(key, sc)
        if system == "dpd":
            direct = estimator.estimate_from_statistic(u, sc, bounds=BOUNDS)
            fix = two_step.estimate_toa_two_step(u, sc, bounds=BOUNDS)
        else:
            u = systems.apply_transmit_time(u, sc.freqs, T0)
            direct, _ = systems.estimate_unknown_t0(u, sc, bounds=BOUNDS)
            fix = two_step.estimate_tdoa_two_step(u, sc, bounds=BOUNDS)
    return jnp.stack([direct, jnp.clip(fix, lo.astype(fix.dtype), hi.astype(fix.dtype))])


@functools.partial(jax.jit, static_argnames=("system", "batch_size"))
def squared_errors(system: str, keys: jax.Array, sc: Scenario, batch_size: int) -> jax.Array:
    """||p_hat - p||^2 of both estimators for each trial key on scene ``sc``.  keys [T] -> [T, 2] m^2."""
    err = lambda k: jnp.sum((estimates(system, k, sc) - sc.emitter) ** 2, -1)
    return jax.lax.map(err, keys, batch_size=batch_size)


def threshold(snrs_db, ratios, factor: float = FACTOR) -> dict:
    """The SNR at which an estimator leaves its bound, by the module docstring's rule.

    snrs_db [S] increasing, ratios [S] = RMSE / bound. Returns dict(grid_db, interp_db,
    below_grid, reached): ``grid_db`` the lowest grid SNR from which on every ratio is in
    [1/factor, factor] (None if the last one is not), ``interp_db`` interpolated as documented,
    ``below_grid`` True when even the lowest grid SNR is in the band (the threshold is at or
    below it).
    """
    s = np.asarray(snrs_db, float)
    lr = np.abs(np.log(np.asarray(ratios, float)))
    ok = lr <= math.log(factor)
    if not ok[-1]:
        return dict(grid_db=None, interp_db=None, below_grid=False, reached=False)
    k = len(s) - 1
    while k > 0 and ok[k - 1]:
        k -= 1
    if k == 0:
        return dict(grid_db=float(s[0]), interp_db=float(s[0]), below_grid=True, reached=True)
    frac = (lr[k - 1] - math.log(factor)) / (lr[k - 1] - lr[k])
    return dict(grid_db=float(s[k]), interp_db=float(s[k - 1] + frac * (s[k] - s[k - 1])), below_grid=False,
                reached=True)


def gap_db(t_dpd: dict, t_two: dict) -> dict:
    """threshold(two-step) - threshold(DPD), dB (grid and interpolated), with a qualifier:
    "exact"; "at least" (DPD's threshold at or below the lowest grid SNR); "at most" (two-step's
    is); "unknown" (both are, or either is not reached: then the values are None)."""
    if not (t_dpd["reached"] and t_two["reached"]):
        return dict(grid_db=None, interp_db=None, qualifier="unknown")
    qual = {(False, False): "exact", (True, False): "at least", (False, True): "at most",
            (True, True): "unknown"}[(t_dpd["below_grid"], t_two["below_grid"])]
    return dict(grid_db=t_two["grid_db"] - t_dpd["grid_db"], interp_db=t_two["interp_db"] - t_dpd["interp_db"],
                qualifier=qual)


def run_system(system: str, preset: Preset) -> dict:
    """RMSE of both estimators and the bound at every SNR of ``preset`` for ``system``."""
    keys = jax.random.split(jax.random.PRNGKey(preset.seed), preset.n_trials)
    L = len(STATIONS)
    rmse, bound, wall, t_start = [], [], [], time.perf_counter()
    for snr in preset.snrs_db:
        t_snr = time.perf_counter()
        sc = scenario(jnp.full((L,), 10.0 ** (-snr / 10.0)))
        se = np.asarray(squared_errors(system, keys, sc, min(preset.batch_size, preset.n_trials)), np.float64)
        rmse.append(np.sqrt(se.mean(0)))
        bound.append(float(systems.error_bound(sc, system)))
        wall.append(time.perf_counter() - t_snr)
    rmse, bound = np.stack(rmse), np.asarray(bound)  # [S, 2], [S]
    out = dict(bound_m=bound.tolist(), wall_s=time.perf_counter() - t_start, wall_s_per_snr=wall)
    for i, est in enumerate(ESTIMATORS):
        ratio = rmse[:, i] / bound
        out[est] = dict(label=LABELS[system][est], rmse_m=rmse[:, i].tolist(), ratio_to_bound=ratio.tolist(),
                        threshold=threshold(preset.snrs_db, ratio))
    out["two_step_over_dpd_rmse"] = (rmse[:, 1] / rmse[:, 0]).tolist()
    out["gap"] = gap_db(out["dpd"]["threshold"], out["two_step"]["threshold"])
    return out


def _fmt_threshold(t: dict, lowest: float, highest: float) -> str:
    if not t["reached"]:
        return f"> {highest:+.0f}"
    if t["below_grid"]:
        return f"<= {lowest:+.0f}"
    return f"{t['grid_db']:+.0f} ({t['interp_db']:+.1f})"


def _fmt_gap(g: dict) -> str:
    if g["grid_db"] is None:
        return g["qualifier"]
    pre = {"exact": "", "at least": ">= ", "at most": "<= ", "unknown": "? "}[g["qualifier"]]
    return f"{pre}{g['grid_db']:+.0f} ({g['interp_db']:+.1f})"


def markdown(result: dict) -> str:
    """The threshold table and the RMSE / bound table (every system, both estimators)."""
    s = result["snrs_db"]
    lo, hi = s[0], s[-1]
    lines = [f"Threshold: lowest SNR (dB per element per bin) from which on RMSE / bound stays in "
             f"[1/{FACTOR}, {FACTOR}]; grid value (interpolated). Gap = two-step - DPD (positive: DPD "
             f"stays on the bound to a lower SNR). {result['n_trials']} trials per SNR.", "",
             "| system | DPD estimator | DPD threshold (dB) | two-step estimator | two-step threshold (dB) | "
             "gap (dB) | RMSE two-step / DPD, max over SNR | at SNR (dB) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for system in systems.SYSTEMS:
        r = result["systems"][system]
        q = np.asarray(r["two_step_over_dpd_rmse"])
        lines.append(f"| {system} | {r['dpd']['label']} | {_fmt_threshold(r['dpd']['threshold'], lo, hi)} | "
                     f"{r['two_step']['label']} | {_fmt_threshold(r['two_step']['threshold'], lo, hi)} | "
                     f"{_fmt_gap(r['gap'])} | {q.max():.3f} | {s[int(q.argmax())]:+.0f} |")
    lines += ["", "RMSE / bound (DPD, two-step) and the bound (m):", "",
              "| SNR (dB) | " + " | ".join(f"{sy} DPD | {sy} two-step | {sy} bound (m)" for sy in systems.SYSTEMS) + " |",
              "| --- |" + " --- | --- | --- |" * len(systems.SYSTEMS)]
    for i, snr in enumerate(s):
        cells = []
        for system in systems.SYSTEMS:
            r = result["systems"][system]
            cells += [f"{r['dpd']['ratio_to_bound'][i]:.3f}", f"{r['two_step']['ratio_to_bound'][i]:.3f}",
                      f"{r['bound_m'][i]:.3g}"]
        lines.append(f"| {snr:+.0f} | " + " | ".join(cells) + " |")
    lines += ["", f"Premise (DPD outperforms two-step at low SNR): {result['premise']['summary']}"]
    return "\n".join(lines) + "\n"


def premise(result: dict) -> dict:
    """Per system: does DPD stay on its bound down to a lower SNR than two-step, and by how many dB."""
    per = {}
    for system in systems.SYSTEMS:
        g = result["systems"][system]["gap"]
        q = g["qualifier"]
        if g["grid_db"] is not None and g["grid_db"] > 0 and q in ("exact", "at least"):
            holds = True
        elif g["grid_db"] is not None and g["grid_db"] <= 0 and q in ("exact", "at most"):
            holds = False
        else:
            holds = None
        per[system] = dict(holds=holds, gap=g)
    word = {True: "holds", False: "does not hold", None: "undecided"}
    text = "; ".join(f"{s}: {word[v['holds']]} (gap {_fmt_gap(v['gap'])} dB)" for s, v in per.items())
    return dict(per_system=per, summary=text)


def plot(path: Path, result: dict) -> None:
    """RMSE of both estimators and the bound against SNR, one panel per system."""
    s = np.asarray(result["snrs_db"])
    fig = new_figure(figsize=(15, 4.8))
    axes = fig.subplots(1, len(systems.SYSTEMS))
    for ax, system in zip(axes, systems.SYSTEMS):
        r = result["systems"][system]
        ax.semilogy(s, r["bound_m"], "k-", lw=2, label="bound (error_bound)")
        for est, style, colour in (("dpd", "o-", "C0"), ("two_step", "s--", "C3")):
            ax.semilogy(s, r[est]["rmse_m"], style, color=colour, ms=4, label=r[est]["label"])
            t = r[est]["threshold"]
            if t["reached"] and not t["below_grid"]:
                ax.axvline(t["interp_db"], color=colour, ls=":", lw=1)
        ax.set_title(f"{system} (gap {_fmt_gap(r['gap'])} dB)")
        ax.set_xlabel("SNR per element per bin (dB)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("RMSE (m)")
    fig.suptitle(f"DPD vs two-step, {result['preset']} preset ({result['n_trials']} trials per SNR; "
                 f"dotted: threshold, RMSE / bound leaves [1/{FACTOR}, {FACTOR}])")
    fig.savefig(path, dpi=110, bbox_inches="tight")


def run(preset: Preset) -> dict:
    """The whole experiment for ``preset`` (float64).  -> the results dict written to results.json."""
    t0 = time.perf_counter()
    with jax.enable_x64(True):
        per = {system: run_system(system, preset) for system in systems.SYSTEMS}
    result = dict(experiment=NAME, preset=preset.name, snrs_db=list(preset.snrs_db), n_trials=preset.n_trials,
                  seed=preset.seed, factor=FACTOR, stations_m=[list(s) for s in STATIONS], emitter_m=list(EMITTER),
                  gain_phases_rad=list(GAIN_PHASES), bounds_m=[list(b) for b in BOUNDS], t0_s=T0,
                  jax=jax.__version__, device=str(jax.devices()[0]), systems=per)
    result["premise"] = premise(result)
    result["wall_s"] = time.perf_counter() - t0
    return result


def main(argv=None) -> dict:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    p.add_argument("--out", required=True, help="output directory (created)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = run(PRESETS[args.preset])
    md = markdown(result)
    plot(out / "rmse_vs_snr.png", result)
    atomic_write_text(out / "table.md", md)
    atomic_write_json(out / "results.json", result)
    print(md)
    print(f"wrote {out / 'results.json'}, table.md and rmse_vs_snr.png ({result['wall_s']:.1f} s)")
    return result


if __name__ == "__main__":
    sys.exit(run_command(main))
