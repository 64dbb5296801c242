"""Free-space optimal geometries per location system, analytic against optimised (issue 18, item 5).

    python -m experiments.system_geometries --out DIR

On :meth:`dpdjax.physics.World.free_space` (10 km map, emitter at the centre, 1 km forbidden
disc, arrays broadside to the emitter, 10 dB per element per bin at 1 km), for each system of
:mod:`dpdjax.systems` and L = 3 and 4 stations: the analytic optimum
(:func:`dpdjax.baselines.gradient.analytic_optimum_bound`; Bishop, Fidan, Anderson, Dogancay and
Pathirana, "Optimality analysis of sensor-target localization geometries", Automatica 46 (2010)
479-492, for the bearing and range terms; the unknown-t0 condition sum_l e_l = 0 from the Schur
complement, docs/design.md section 4c) against projected Adam through the system's bound
(:func:`dpdjax.baselines.gradient.optimize_geometry` with ``system=``, 16 starts, 300 steps:
the budget of tests/test_system_geometry.py, so L = 3 shares its compiled programs).

Every optimum has all stations on the forbidden circle with sum_l exp(2 i theta_l) = 0 (bearings
theta_l from the emitter); unknown t0 adds sum_l exp(i theta_l) = 0. The table reports the two
sums for the optimised geometry, its bound over the analytic one, and the per-station
information terms at r = R that decide which part of the information dominates.

Writes DIR/system_geometries.png (one panel per system and L), .json and .md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import dpdjax.systems as systems
from dpdjax.baselines.gradient import analytic_optimum_bound, optimize_geometry
from dpdjax.cliutil import OneLineParser, run_command
from dpdjax.crlb import waveform_constants
from dpdjax.physics import SPEED_OF_LIGHT, World, element_offsets, wavenumber
from dpdjax.plotting import new_figure
from experiments.cli import write_results

NAME = "system_geometries"
N_STATIONS = (3, 4)
N_STARTS, STEPS, SEED = 16, 300, 0


def information_terms(world: World) -> dict:
    """Per-station information terms at r = R (1/m^2, without the common factor eta(R)): the
    bearing term A / R^2 (aperture), the range term B = M B2 / c^2 (bandwidth) and the aoa model's
    Gaussian factor g = M P / (sigma^2 + M P)."""
    R = world.forbidden_radius
    energy, b2 = waveform_constants(world.waveform, world.freqs)
    d2 = float((element_offsets(world.n_elements, world.carrier_hz) ** 2).sum())
    a = wavenumber(world.carrier_hz) ** 2 * d2 / R ** 2
    b = world.n_elements * float(b2) / SPEED_OF_LIGHT ** 2
    amp2 = (10.0 ** (float(world.snr_db) / 20.0) * world.ref_distance / R) ** 2
    mp = world.n_elements * amp2 * float(energy) / world.waveform.size
    return dict(bearing_term_per_m2=float(a), range_term_per_m2=float(b), range_over_bearing=float(b / a),
                aoa_gaussian_factor=float(mp / (1 + mp)))


def one(world: World, system: str, n_stations: int) -> dict:
    """Optimise ``system``'s bound for ``n_stations`` and compare with the analytic optimum."""
    t0 = time.perf_counter()
    res = optimize_geometry(world, jax.random.PRNGKey(SEED), n_stations=n_stations, n_starts=N_STARTS, steps=STEPS,
                            system=system)
    st = np.asarray(res.stations, np.float64)
    rel = st - np.asarray(world.emitter)
    theta = np.arctan2(rel[:, 1], rel[:, 0])
    opt = float(analytic_optimum_bound(world, n_stations, system))
    # The analytic geometry drawn: evenly spaced on the circle, rotated onto the first station.
    ana_th = theta[0] + 2 * np.pi * np.arange(n_stations) / n_stations
    ana = np.asarray(world.emitter) + world.forbidden_radius * np.stack([np.cos(ana_th), np.sin(ana_th)], -1)
    return dict(system=system, n_stations=n_stations, stations_m=st.round(2).tolist(),
                bearings_deg=np.rad2deg(theta).round(2).tolist(), ranges_m=np.hypot(*rel.T).round(2).tolist(),
                bound_m=float(res.bound), analytic_bound_m=opt, ratio=float(res.bound) / opt,
                analytic_bound_of_even_ring_m=float(systems.error_bound(world.scenario(jnp.asarray(ana)), system)),
                sum_exp_2i_theta=float(abs(np.exp(2j * theta).sum())), sum_exp_i_theta=float(abs(np.exp(1j * theta).sum())),
                analytic_stations_m=ana.round(2).tolist(), wall_s=time.perf_counter() - t0)


def markdown(rows, terms) -> str:
    lines = [f"Free space, R = 1 km, optimize_geometry ({N_STARTS} starts, {STEPS} steps) against the analytic "
             "optimum. |sum exp(2i theta)| and |sum exp(i theta)| of the optimised bearings.", "",
             "| system | L | optimised bound (m) | analytic bound (m) | optimised / analytic | "
             "|sum exp(2i theta)| | |sum exp(i theta)| | ranges (m) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['system']} | {r['n_stations']} | {r['bound_m']:.5f} | {r['analytic_bound_m']:.5f} | "
                     f"{r['ratio']:.6f} | {r['sum_exp_2i_theta']:.4f} | {r['sum_exp_i_theta']:.4f} | "
                     f"{min(r['ranges_m']):.1f}-{max(r['ranges_m']):.1f} |")
    lines += ["", f"Per-station terms at r = R (times eta(R)): bearing A/R^2 = {terms['bearing_term_per_m2']:.3e} /m^2, "
              f"range M B2/c^2 = {terms['range_term_per_m2']:.3e} /m^2 (ratio {terms['range_over_bearing']:.2f}); "
              f"aoa Gaussian factor M P/(sigma^2 + M P) = {terms['aoa_gaussian_factor']:.4f}."]
    return "\n".join(lines) + "\n"


def plot(path: Path, world: World, rows) -> None:
    fig = new_figure(figsize=(4.2 * len(systems.SYSTEMS), 4.2 * len(N_STATIONS)))
    axes = np.asarray(fig.subplots(len(N_STATIONS), len(systems.SYSTEMS))).reshape(len(N_STATIONS), -1)
    circle = np.linspace(0, 2 * np.pi, 200)
    em = np.asarray(world.emitter)
    R = world.forbidden_radius
    for r in rows:
        ax = axes[N_STATIONS.index(r["n_stations"]), systems.SYSTEMS.index(r["system"])]
        ax.plot(em[0] + R * np.cos(circle), em[1] + R * np.sin(circle), color="0.6", lw=1)
        st, ana = np.asarray(r["stations_m"]), np.asarray(r["analytic_stations_m"])
        for p in st:
            ax.plot([em[0], p[0]], [em[1], p[1]], color="C0", lw=0.8)
        ax.plot(*ana.T, "o", mfc="none", mec="C3", ms=13, label="an analytic optimum (evenly spaced)")
        ax.plot(*st.T, "^", color="C0", ms=8, label="optimize_geometry")
        ax.plot(*em, "k*", ms=12, label="emitter")
        ax.set_aspect("equal")
        lim = 1.35 * R
        ax.set_xlim(em[0] - lim, em[0] + lim)
        ax.set_ylim(em[1] - lim, em[1] + lim)
        ax.set_title(f"{r['system']}, L = {r['n_stations']}: {r['bound_m']:.3f} m\n"
                     f"(analytic {r['analytic_bound_m']:.3f} m, ratio {r['ratio']:.4f})", fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Free-space optimal geometries per system (forbidden disc R = 1 km; Bishop et al. 2010)")
    fig.savefig(path, dpi=110, bbox_inches="tight")


def main(argv=None) -> dict:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory (created)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    world = World.free_space()
    rows = [one(world, s, n) for n in N_STATIONS for s in systems.SYSTEMS]
    terms = information_terms(world)
    result = dict(experiment=NAME, n_starts=N_STARTS, steps=STEPS, seed=SEED, forbidden_radius_m=world.forbidden_radius,
                  snr_db_at_1km=float(world.snr_db), terms=terms, rows=rows, jax=jax.__version__,
                  wall_s=time.perf_counter() - t0)
    md = markdown(rows, terms)
    plot(out / f"{NAME}.png", world, rows)
    return write_results(out, NAME, result, md, result["wall_s"])


if __name__ == "__main__":
    sys.exit(run_command(main))
