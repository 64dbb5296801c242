"""Generate the tutorial notebooks from this file, and optionally execute them.

    python notebooks/build_notebooks.py                    # write the three .ipynb files, no outputs
    python notebooks/build_notebooks.py --execute          # write them, run them full size, save outputs
    python notebooks/build_notebooks.py --execute --only 02 --size small
    python notebooks/build_notebooks.py --outdir /tmp/nb   # write elsewhere (the tests compare sources)

The notebooks are kept here as code so that a change to them reads as a diff of Python and
Markdown, not of JSON. Writing without ``--execute`` drops the outputs of the committed files;
commit them after ``--execute`` (full size), which is what the repository holds.

Each notebook reads ``DPDJAX_NOTEBOOK_SIZE`` ("full", the default, or "small": coarse grids,
few realisations and the "test" training preset, for the test suite). Notebook 03 writes its
training run into a fresh temporary directory, inside ``DPDJAX_NOTEBOOK_OUT`` when that is set.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import tempfile
import textwrap
import time

import nbformat

HERE = os.path.dirname(os.path.abspath(__file__))
KERNEL_NAME = "dpdjax-python"  # the kernel the build and the tests run: this interpreter
KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}  # for readers
CELL_TIMEOUT_S = 1800


def md(text: str) -> nbformat.NotebookNode:
    return nbformat.v4.new_markdown_cell(textwrap.dedent(text).strip("\n"))


def code(text: str) -> nbformat.NotebookNode:
    return nbformat.v4.new_code_cell(textwrap.dedent(text).strip("\n"))


# ---------------------------------------------------------------------------------------
# SHARED CELLS
# ---------------------------------------------------------------------------------------
SIZE_NOTE = """
**Size switch.** The environment variable `DPDJAX_NOTEBOOK_SIZE` is `full` (default: the
figures committed with this notebook) or `small` (coarse grids, few realisations, the
shortest training preset: a fraction of the time; what the test suite runs).
"""

SETUP = """
import io
import os
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

SIZE = os.environ.get("DPDJAX_NOTEBOOK_SIZE", "full")
if SIZE not in ("full", "small"):
    raise ValueError(f"DPDJAX_NOTEBOOK_SIZE: must be 'full' or 'small', got {SIZE!r}")
SMALL = SIZE == "small"
KM = 1e-3  # plots are in km, the package works in metres


def show(fig):
    # dpdjax.plotting selects the Agg backend, which turns off inline figures:
    # display each figure explicitly, as a modest-resolution PNG.
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    display(Image(buf.getvalue()))


print(f"size {SIZE}; JAX {jax.__version__} on {jax.devices()[0].platform}")
"""

# ---------------------------------------------------------------------------------------
# 01: THE WORLD AND ITS SIGNALS
# ---------------------------------------------------------------------------------------
NB01 = [
    md("""
    # 01 · The world and its signals

    This notebook teaches the simulated world and the signal model that everything else in
    `dpdjax` builds on:

    1. the paper's 10 km map (section 4.1): the emitter, the forbidden disc, and the low-SNR
       regions of the noise field;
    2. free-space path loss and the SNR per element per bin across the map;
    3. the observations $z_\\ell(j,k)$ of one station geometry (eqs. 1–11): their magnitudes
       per frequency bin, the phase across the array (bearing) and across bins (delay);
    4. the sufficient statistics $u_\\ell(j)$ of the corrected eq. 12 and their exact
       Gaussian distribution around the noise-free mean;
    5. drawing $u_\\ell(j)$ directly from that distribution (`sample_statistic`, what the
       RL environment does) against full synthesis of all $K$ snapshots.
    """ + SIZE_NOTE),
    code(SETUP),
    code("""
    from dpdjax.estimator import dpd_statistic, noise_estimate
    from dpdjax.physics import SPEED_OF_LIGHT, World, mean_signal, sample_statistic, synthesize
    from dpdjax.plotting import noise_field_grid, plot_map

    N_GRID = 81 if SMALL else 201  # map grid per side
    N_REAL = 300 if SMALL else 4000  # Monte-Carlo realisations
    """),
    md("""
    ## 1. The map

    `World.default()` is the environment of the paper's section 4.1: a 10 km × 10 km square
    with an isotropic emitter at the centre and a 1 km forbidden disc around it. The signal
    constants are chosen in `dpdjax/physics.py`: a 300 MHz carrier, a two-element
    half-wavelength array (an interferometer direction finder), $J = 32$ bins 20 kHz apart
    and $K = 8$ time sections. The bin spacing keeps the delay period $c/\\Delta f$ longer than
    the map's diagonal, so the position search of eq. 14 over the whole map is unambiguous.
    """),
    code("""
    world = World.default()
    J, K = world.waveform.shape
    df = float(world.freqs[1] - world.freqs[0])
    print(f"map {world.extent * KM:.0f} km square, forbidden radius {world.forbidden_radius * KM:.1f} km, "
          f"emitter at {np.asarray(world.emitter)} m")
    print(f"carrier {world.carrier_hz / 1e6:.0f} MHz (wavelength {world.wavelength:.3f} m), "
          f"M = {world.n_elements} elements at half a wavelength")
    print(f"J = {J} bins x {df / 1e3:.0f} kHz = {J * df / 1e3:.0f} kHz, K = {K} sections")
    print(f"range mainlobe c/(J df) = {SPEED_OF_LIGHT / (J * df):.0f} m, "
          f"delay period c/df = {SPEED_OF_LIGHT / df / 1e3:.2f} km > diagonal {world.extent * np.sqrt(2) * KM:.2f} km")
    print(f"SNR per element per bin at {world.ref_distance:.0f} m in a clear region: {float(world.snr_db):.0f} dB")
    """),
    md("""
    The geometry used in this notebook and the next: three stations, the first of them inside
    the low-SNR cluster that sits north-east of the forbidden disc.
    """),
    code("""
    stations = jnp.array([[1300.0, 600.0], [-2500.0, 1500.0], [-500.0, -3000.0]])  # [L, 2] m
    L = stations.shape[0]

    fig, ax = plt.subplots(figsize=(6, 5))
    im = plot_map(ax, world, geometries={"stations": np.asarray(stations)}, title="World.default()")
    for l, p in enumerate(np.asarray(stations) * KM):
        ax.annotate(f"  {l + 1}", p, color="C0", fontsize=11, weight="bold")
    fig.colorbar(im, ax=ax, label="noise rise (dB)")
    show(fig)
    """),
    md("""
    ## 2. The noise field: low-SNR regions

    The noise is spatially white with a per-station variance, eq. 10:
    $\\mathbf W = \\operatorname{diag}(\\sigma_1^2,\\dots,\\sigma_L^2) \\otimes \\mathbf I_M$.
    The map sets $\\sigma_\\ell^2 = 10^{f(\\mathbf p_\\ell)/10}$, with $f$ (dB above the floor) a
    sum of anisotropic Gaussian bumps: the green regions of the paper's Fig. 3. A point is "in a
    low-SNR region" where the rise exceeds 3 dB (black contour, `World.in_low_snr`). Three
    clusters cut the ring of best positions just outside the forbidden disc and leave three
    gaps about 120° apart (near bearings 85°, 205° and 325°); two more lie on the approach from
    the edge. The profile on the right reads the field along the dashed circle of radius 1.3 km.
    """),
    code("""
    xs, ys, field = noise_field_grid(world, n=N_GRID)
    bearing = np.linspace(-180.0, 180.0, 721)
    ring = 1300.0 * np.stack([np.cos(np.deg2rad(bearing)), np.sin(np.deg2rad(bearing))], -1)
    ring_db = np.asarray(world.noise_db(jnp.asarray(ring)))

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    im = axes[0].imshow(field, origin="lower", extent=[xs[0] * KM, xs[-1] * KM, ys[0] * KM, ys[-1] * KM],
                        cmap="Greens")
    axes[0].contour(xs * KM, ys * KM, field, levels=[3.0], colors="k", linewidths=0.8)
    axes[0].add_patch(plt.Circle((0, 0), world.forbidden_radius * KM, color="grey", alpha=0.4, lw=0))
    axes[0].plot(ring[:, 0] * KM, ring[:, 1] * KM, "--", color="C3", lw=0.8)
    axes[0].set(xlabel="x (km)", ylabel="y (km)", title="noise rise (dB), 3 dB contour")
    fig.colorbar(im, ax=axes[0])
    axes[1].plot(bearing, ring_db, color="C3")
    axes[1].axhline(3.0, color="k", lw=0.8, ls=":")
    axes[1].set(xlabel="bearing from the emitter (deg)", ylabel="noise rise (dB)",
                title="along the 1.3 km circle", xlim=(-180, 180))
    show(fig)
    """),
    md("""
    ## 3. Path loss and SNR across the map

    The channel gain follows free-space path loss (section 4.1),
    $|b_\\ell| \\propto \\lambda_c / (4\\pi d_\\ell)$, normalised so that the SNR per element per bin,
    $|b_\\ell|^2 |s|^2/\\sigma_\\ell^2$, is 10 dB at 1 km in a clear region. `World.snr_db_at` adds
    the two effects: $-20\\log_{10}(d/1\\,\\mathrm{km})$ from path loss and $-f(\\mathbf p)$ from the
    noise field, so the contours of SNR become the irregular rings the paper describes. The
    coherent gain $JKM = 512$ (27 dB) comes on top of this in the estimator.
    """),
    code("""
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    snr_map = np.array(world.snr_db_at(jnp.asarray(np.stack([gx, gy], -1))))
    snr_map[np.hypot(gx, gy) < world.forbidden_radius] = np.nan

    dist = np.linspace(world.forbidden_radius, world.half_extent, 400)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    im = axes[0].imshow(snr_map, origin="lower", extent=[xs[0] * KM, xs[-1] * KM, ys[0] * KM, ys[-1] * KM],
                        cmap="viridis")
    cs = axes[0].contour(xs * KM, ys * KM, snr_map, levels=[-10, -5, 0, 5], colors="w", linewidths=0.7)
    axes[0].clabel(cs, fmt="%d dB", fontsize=7)
    axes[0].set(xlabel="x (km)", ylabel="y (km)", title="SNR per element per bin (dB)")
    fig.colorbar(im, ax=axes[0])
    for b_deg, name in [(85.0, "85 deg (a gap)"), (25.0, "25 deg (cluster A)"), (-40.0, "-40 deg (approach)")]:
        line = dist[:, None] * np.array([np.cos(np.deg2rad(b_deg)), np.sin(np.deg2rad(b_deg))])
        axes[1].plot(dist * KM, np.asarray(world.snr_db_at(jnp.asarray(line))), label=name)
    axes[1].plot(dist * KM, float(world.snr_db) - 20 * np.log10(dist / world.ref_distance), "k--", lw=0.8,
                 label="free space")
    axes[1].set(xlabel="distance from the emitter (km)", ylabel="SNR (dB)", title="radial profiles")
    axes[1].legend(fontsize=8)
    show(fig)
    """),
    md("""
    ## 4. One geometry as a `Scenario`

    `world.scenario(stations)` builds the `Scenario` of eqs. 1–11 for this geometry: the gains
    $b_\\ell$ from path loss (with the carrier phase $-\\kappa d_\\ell$), the noise variances
    $\\sigma_\\ell^2$ from the field, and each two-element array broadside to the map centre.
    It is a differentiable function of `stations`, which notebook 02 uses.
    """),
    code("""
    sc = world.scenario(stations)
    rng = np.linalg.norm(np.asarray(stations - world.emitter), axis=-1)
    snr = np.asarray(world.snr_db_at(stations))
    rise = np.asarray(world.noise_db(stations))
    gain, noise = np.abs(np.asarray(sc.gains)), np.asarray(sc.noise_var)
    axis_deg = np.rad2deg(np.asarray(sc.array_angles))
    print("station   range (m)   |b_l|   sigma_l^2   noise rise (dB)   SNR (dB)   array axis (deg)")
    for l in range(L):
        print(f"{l + 1:>7} {rng[l]:>11.0f} {gain[l]:>7.2f} {noise[l]:>11.2f} {rise[l]:>17.1f} {snr[l]:>10.1f}"
              f" {axis_deg[l]:>18.1f}")
    """),
    md("""
    ## 5. Synthesised observations (eq. 2)

    In bin $j$ and time section $k$ station $\\ell$ receives (eq. 2, one emitter, with the noise
    of eqs. 9–10)

    $$\\mathbf z_\\ell(j,k) = b_\\ell\\,\\mathbf a_\\ell(\\mathbf p)\\,e^{-i\\omega_j\\tau_\\ell(\\mathbf p)}\\,s(j,k)
    + \\mathbf n_\\ell(j,k), \\qquad \\mathbf n_\\ell \\sim \\mathcal{CN}(0, \\sigma_\\ell^2 \\mathbf I_M),$$

    with a known unit-modulus waveform $s(j,k)$. `synthesize(key, sc)` draws $\\mathbf z$
    ([L, J, K, M]); `mean_signal(sc)` is its noise-free mean. Station 1, in the low-SNR
    cluster, is buried in noise; stations 2 and 3 sit near 0 dB per element per bin.
    """),
    code("""
    key = jax.random.PRNGKey(0)
    z = synthesize(key, sc)  # [L, J, K, M] complex
    mu = mean_signal(sc)
    f_khz = np.asarray(world.freqs) / 1e3
    print("z:", z.shape, z.dtype)

    fig, axes = plt.subplots(1, L, figsize=(12, 3.4), sharey=True)
    for l, ax in enumerate(axes):
        for k in range(K):
            ax.plot(f_khz, np.abs(np.asarray(z[l, :, k, 0])), ".", color="C0", ms=3, alpha=0.6)
        ax.plot(f_khz, np.abs(np.asarray(mu[l, :, 0, 0])), "k-", lw=1.5, label="|mean| = |b_l|")
        ax.axhline(np.sqrt(float(sc.noise_var[l])), color="C3", ls="--", lw=1, label="noise std")
        ax.set(title=f"station {l + 1}: SNR {snr[l]:.1f} dB", xlabel="bin frequency (kHz)", yscale="log")
    axes[0].set_ylabel("|z_l(j, k)|, element 1, all k")
    axes[0].legend(fontsize=8)
    show(fig)
    """),
    md("""
    ### Phase across the array: the bearing

    The steering vector $\\mathbf a_\\ell(\\mathbf p)[m] = e^{i\\kappa d_m \\cos\\theta_\\ell}$ of a
    half-wavelength two-element array puts a phase difference $\\pi\\cos\\theta_\\ell$ between the
    elements, the same in every bin and section; $\\theta_\\ell$ is the angle between the array
    axis and the direction to the emitter. The map turns every array broadside to its centre,
    which is where the emitter is, so here $\\theta_\\ell = 90°$ and the difference is zero. To see
    the interferometer at work, station 2's array is turned by 0°, 30° and 60° off broadside
    (`world.scenario(stations, array_angles=...)`). The histograms are the measured
    differences $\\arg(z_{\\ell,2}\\,\\bar z_{\\ell,1})$ over all $(j,k)$; the black line is the
    noise-free value. A two-element array measures only $\\cos\\theta$: it cannot tell front
    from back.
    """),
    code("""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.0), sharey=True)
    for ax, turn in zip(axes, (0.0, 30.0, 60.0)):
        sc_turned = world.scenario(stations, array_angles=sc.array_angles + np.deg2rad(turn))
        z_t, mu_t = synthesize(key, sc_turned), mean_signal(sc_turned)
        dphi = np.angle(np.asarray(z_t[1, ..., 1] * jnp.conj(z_t[1, ..., 0])))  # station 2, [J, K]
        dphi_true = float(np.angle(np.asarray(mu_t[1, 0, 0, 1] * jnp.conj(mu_t[1, 0, 0, 0]))))
        ax.hist(dphi.ravel(), bins=36, range=(-np.pi, np.pi), color="C0", alpha=0.7)
        ax.axvline(dphi_true, color="k", lw=2)
        ax.set(title=f"turned {turn:.0f} deg: pi cos(theta) = {round(dphi_true, 2) + 0.0:+.2f} rad",
               xlabel="phase difference (rad)")
    axes[0].set_ylabel("count over (j, k)")
    show(fig)
    """),
    md("""
    ## 6. The sufficient statistics (eq. 12, corrected)

    With the waveform known, the least-squares estimate of $b_\\ell\\boldsymbol\\gamma_\\ell(j)$,
    $\\boldsymbol\\gamma_\\ell(j) = \\mathbf a_\\ell(\\mathbf p)e^{-i\\omega_j\\tau_\\ell(\\mathbf p)}$ (station
    $\\ell$'s block of $\\Gamma(j)$, eq. 8), is

    $$\\mathbf u_\\ell(j) = \\frac{1}{S_j}\\sum_k \\bar s(j,k)\\,\\mathbf z_\\ell(j,k), \\qquad S_j = \\sum_k |s(j,k)|^2 .$$

    This is eq. 12 read as $\\mathbf U(j) = \\mathbf Z_{zv}(j)\\mathbf Z_{vv}^{-1}(j)$ (the printed
    $\\mathbf Z^H_{vz}$ is a typo). By eq. 11 the noise is uncorrelated with the waveform, and
    exactly, for Gaussian noise,

    $$\\mathbf u_\\ell(j) \\sim \\mathcal{CN}\\big(b_\\ell\\boldsymbol\\gamma_\\ell(j),\\; \\sigma_\\ell^2/S_j\\,\\mathbf I_M\\big),$$

    independent over $(\\ell, j)$. The $K$ snapshots collapse into one vector per bin, with
    the SNR raised by $S_j = K$. `dpd_statistic(z, sc)` computes it; applied to the noise-free
    `mean_signal` it returns the mean $b_\\ell\\boldsymbol\\gamma_\\ell(j)$.

    In the complex plane the noise-free means of the 32 bins lie on a circle of radius
    $|b_\\ell|$ (the phase turns with the bin, by the delay); the statistics scatter around
    them with standard deviation $\\sigma_\\ell/\\sqrt{S_j}$ (dashed circles).
    """),
    code("""
    u = dpd_statistic(z, sc)  # [L, J, M]
    u_mean = dpd_statistic(mu, sc)  # b_l gamma_l(j)
    s_j = np.asarray(jnp.sum(jnp.abs(sc.waveform) ** 2, axis=-1))  # S_j = K here
    std_u = np.sqrt(np.asarray(sc.noise_var)[:, None] / s_j[None, :])  # [L, J]

    fig, axes = plt.subplots(1, L, figsize=(12, 4))
    t = np.linspace(0, 2 * np.pi, 60)
    for l, ax in enumerate(axes):
        um, uu = np.asarray(u_mean[l, :, 0]), np.asarray(u[l, :, 0])
        for j in range(J):
            ax.plot(um[j].real + std_u[l, j] * np.cos(t), um[j].imag + std_u[l, j] * np.sin(t), "--",
                    color="grey", lw=0.4)
            ax.plot([um[j].real, uu[j].real], [um[j].imag, uu[j].imag], "-", color="C0", lw=0.5)
        ax.plot(uu.real, uu.imag, ".", color="C0", label="u_l(j)")
        ax.plot(um.real, um.imag, "k+", label="b_l gamma_l(j)")
        ax.set(title=f"station {l + 1}", xlabel="Re", aspect="equal")
    axes[0].set_ylabel("Im (element 1)")
    axes[0].legend(fontsize=8, loc="lower left")
    show(fig)
    """),
    md("""
    ### Phase across bins: the delay

    Dividing out the mean's carrier phase, the phase of $\\mathbf u_\\ell(j)$ falls linearly with
    the bin frequency, $-\\omega_j\\tau_\\ell$: its slope is the time of arrival, which is where the
    range information of the model comes from (the waveform includes the transmit time). A
    straight-line fit to the noisy phases of stations 2 and 3 recovers their range to within
    tens of metres from this one realisation (the range mainlobe is 468 m wide); station 1's
    phases are mostly noise.
    """),
    code("""
    ref = np.asarray(u_mean[:, J // 2, 0])  # the centre bin's phase as reference
    fig, ax = plt.subplots(figsize=(6, 4))
    for l in range(L):
        ph = np.unwrap(np.angle(np.asarray(u[l, :, 0]) * np.conj(ref[l])))
        ph0 = np.unwrap(np.angle(np.asarray(u_mean[l, :, 0]) * np.conj(ref[l])))
        slope = np.polyfit(2 * np.pi * np.asarray(world.freqs), ph, 1)[0]
        ax.plot(f_khz, ph0, "-", color=f"C{l}", lw=1)
        ax.plot(f_khz, ph, ".", color=f"C{l}",
                label=f"station {l + 1}: range {rng[l]:.0f} m, fitted {-slope * SPEED_OF_LIGHT:.0f} m")
    ax.set(xlabel="bin frequency (kHz)", ylabel="phase of u_l(j) (rad, unwrapped)",
           title="phase across the band = -omega_j tau_l")
    ax.legend(fontsize=7)
    show(fig)
    """),
    md("""
    ### The distribution over many realisations

    Standardised by the mean and the predicted standard deviation,
    $\\mathbf e = (\\mathbf u - b\\boldsymbol\\gamma)\\sqrt{S_j}/\\sigma_\\ell$ should be
    $\\mathcal{CN}(0, 1)$: real and imaginary parts $\\mathcal N(0, 1/2)$. The residual of the
    least-squares fit gives each station its own noise estimate from the data alone
    (`noise_estimate`), $\\hat\\sigma_\\ell^2 = \\sum_{jkm}|z - s u|^2/((K-1)JM)$, distributed as
    $\\sigma_\\ell^2\\,\\Gamma((K-1)JM, 1)/((K-1)JM)$ and independent of $\\mathbf u$.
    """),
    code("""
    keys = jax.random.split(jax.random.PRNGKey(1), N_REAL)


    @jax.jit
    def full_synthesis(keys):
        def one(k):
            z = synthesize(k, sc)
            return dpd_statistic(z, sc), noise_estimate(z, sc)
        return jax.vmap(one)(keys)


    @jax.jit
    def exact_sampling(keys):
        return jax.vmap(lambda k: sample_statistic(k, sc))(keys)


    def standardise(u_draws):
        return np.asarray((u_draws - u_mean) * jnp.sqrt(jnp.asarray(s_j)[None, None, :, None]
                                                        / sc.noise_var[None, :, None, None]))


    u_syn, s2_syn = full_synthesis(keys)
    e_syn = standardise(u_syn)
    print("E|e|^2 per station (1 expected):", np.round(np.mean(np.abs(e_syn) ** 2, axis=(0, 2, 3)), 3))
    print("mean sigma_hat^2 / sigma^2 per station (1 expected):",
          np.round(np.asarray(jnp.mean(s2_syn / sc.noise_var, axis=0)), 3))
    """),
    md("""
    ## 7. Exact-distribution sampling against full synthesis

    Because $(\\mathbf u, \\hat\\sigma^2)$ has the closed-form distribution above, the RL
    environment never synthesises the $K$ snapshots: `sample_statistic(key, sc)` draws
    $\\mathbf u$ and $\\hat\\sigma^2$ directly, $O(LJM)$ random numbers instead of $O(LJKM)$ and
    no projection. Both routes give the same distribution (also a test in `tests/`):
    """),
    code("""
    u_ex, s2_ex = exact_sampling(keys)
    e_ex = standardise(u_ex)
    dof = (K - 1) * J * world.n_elements

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    grid = np.linspace(-3, 3, 200)
    bins = np.linspace(-3, 3, 41)
    axes[0].hist(e_syn.real.ravel(), bins=bins, density=True, histtype="step", lw=1.5, label="full synthesis")
    axes[0].hist(e_ex.real.ravel(), bins=bins, density=True, histtype="step", lw=1.5, label="exact sampling")
    axes[0].plot(grid, np.exp(-grid ** 2) / np.sqrt(np.pi), "k--", lw=1, label="N(0, 1/2)")
    axes[0].set(xlabel="Re e (all stations, bins, elements)", ylabel="density", title="standardised statistic")
    axes[0].legend(fontsize=8)
    r_syn = np.asarray(s2_syn / sc.noise_var).ravel()
    r_ex = np.asarray(s2_ex / sc.noise_var).ravel()
    rb = np.linspace(0.6, 1.4, 41)
    axes[1].hist(r_syn, bins=rb, density=True, histtype="step", lw=1.5, label="full synthesis")
    axes[1].hist(r_ex, bins=rb, density=True, histtype="step", lw=1.5, label="exact sampling")
    draws = np.random.default_rng(2).gamma(dof, size=200_000) / dof
    axes[1].hist(draws, bins=rb, density=True, histtype="step", color="k", ls="--", lw=1,
                 label=f"Gamma({dof}, 1) / {dof}")
    axes[1].set(xlabel="sigma_hat^2 / sigma^2", title="noise estimate")
    axes[1].legend(fontsize=8)
    show(fig)
    """),
    code("""
    def best_time(fn, n_repeat=5):
        fn(keys)[0].block_until_ready()  # compiled above; one warm call
        times = []
        for _ in range(n_repeat):
            t0 = time.perf_counter()
            fn(keys)[0].block_until_ready()
            times.append(time.perf_counter() - t0)
        return min(times)


    t_syn, t_ex = best_time(full_synthesis), best_time(exact_sampling)
    print(f"{N_REAL} realisations: full synthesis {t_syn * 1e3:.1f} ms, exact sampling {t_ex * 1e3:.1f} ms "
          f"({t_syn / t_ex:.1f}x faster)")
    """),
    md("""
    **Summary.** The world is a map with path loss and a noise field; a geometry turns into a
    `Scenario`; its observations reduce exactly to one Gaussian vector per station and bin.
    Notebook 02 finds the emitter from these statistics (eq. 14) and asks how well any
    estimator can do (eq. 15).
    """),
]

# ---------------------------------------------------------------------------------------
# 02: DPD AND THE CRAMER-RAO BOUND
# ---------------------------------------------------------------------------------------
NB02 = [
    md("""
    # 02 · DPD cost surfaces and the Cramér–Rao bound

    This notebook teaches how the emitter is located and how well it can be:

    1. the direct position determination (DPD) cost of eq. 14 over the map, station by station
       and combined, and zoomed to the emitter;
    2. the estimator (`estimate`) and its Monte-Carlo RMSE (eq. 28) against the error bound;
    3. the Cramér–Rao bound (corrected eq. 15) by three routes that agree;
    4. the bound as a map, when one station moves and the others stay put, and its gradient
       by `jax.grad` as a vector field;
    5. gradient-based geometry optimisation through the bound (`optimize_geometry`), step by
       step, on the true world and on the empirical free-space model (the paper's Fig. 7).
    """ + SIZE_NOTE),
    code(SETUP),
    code("""
    import optax
    from matplotlib.colors import LogNorm

    from dpdjax.baselines.common import bound_of
    from dpdjax.baselines.gradient import analytic_optimum_bound, optimize_geometry
    from dpdjax.crlb import crlb, crlb_closed_form, crlb_fim, error_bound
    from dpdjax.estimator import dpd_cost, estimate, grid_points, rmse
    from dpdjax.physics import World, mean_signal, synthesize
    from dpdjax.plotting import noise_field_grid, plot_map

    MAP_RES = 200.0 if SMALL else 40.0  # m, cost-surface grid over the whole map
    ZOOM_RES = 40.0 if SMALL else 8.0  # m, zoom of +-1 km around the emitter
    N_MC = 48 if SMALL else 400  # Monte-Carlo realisations of the estimator
    N_BOUND = 41 if SMALL else 161  # bound map grid per side
    N_QUIVER = 11 if SMALL else 21  # gradient field grid per side
    N_STARTS, N_STEPS = (8, 100) if SMALL else (64, 400)  # optimize_geometry
    """),
    md("""
    ## 1. Geometry and data

    The geometry of notebook 01: station 1 in the low-SNR cluster north-east of the forbidden
    disc, stations 2 and 3 in the clear. One realisation of the observations $\\mathbf z$ (eq. 2).
    """),
    code("""
    world = World.default()
    stations = jnp.array([[1300.0, 600.0], [-2500.0, 1500.0], [-500.0, -3000.0]])  # [L, 2] m
    L = stations.shape[0]
    sc = world.scenario(stations)
    z = synthesize(jax.random.PRNGKey(0), sc)
    z_clean = mean_signal(sc)
    h = world.half_extent
    map_bounds = ((-h, h), (-h, h))
    print(f"error bound of this geometry: {float(error_bound(sc)):.2f} m")
    """),
    md("""
    ## 2. The DPD cost (eq. 14, corrected)

    With the gains $b_\\ell$ concentrated out, the maximum-likelihood position maximises

    $$C(\\mathbf p) = \\sum_{\\ell=1}^L \\sigma_\\ell^{-2}\\,\\Big|\\sum_{j=1}^J S_j\\,e^{+i\\omega_j\\tau_\\ell(\\mathbf p)}\\,
    \\mathbf a_\\ell^H(\\mathbf p)\\,\\mathbf u_\\ell(j)\\Big|^2 \\qquad\\text{(eq. 14)}$$

    (the paper's "$e^{j\\omega\\tau}$" is $e^{+i\\omega\\tau}$; with non-constant $S_j$ the bins are
    weighted by $S_j$). Each station's term is a beam in range and bearing: the delay sum is
    sharp in range (mainlobe $c/(J\\Delta f) = 468$ m wide) and the two-element array is broad
    in bearing and cannot tell front from back. One station draws a ring, two give crossings,
    three a single peak. `dpd_cost(z, sc, points)` evaluates $C$; below, each station's term
    alone (the scenario cut to that station) and the sum, in dB below the sum's maximum.
    """),
    code("""
    pts, (nx, ny) = grid_points(map_bounds, MAP_RES)
    gxs = np.linspace(-h, h, nx) * KM


    def one_station(scenario, l):
        # The scenario restricted to station l: every per-station field cut to [l].
        cut = lambda x: x[l:l + 1]
        return scenario.replace(stations=cut(scenario.stations), array_angles=cut(scenario.array_angles),
                                gains=cut(scenario.gains), noise_var=cut(scenario.noise_var))


    def cost_db(c, c_max=None):
        c = np.asarray(c).reshape(nx, ny).T  # grid_points is x-major: transpose to image rows = y
        return 10 * np.log10(c / (c.max() if c_max is None else c_max))


    total = dpd_cost(z, sc, pts)
    c_max = float(total.max())
    panels = [(f"station {l + 1} alone", cost_db(dpd_cost(z[l:l + 1], one_station(sc, l), pts), c_max))
              for l in range(L)]
    panels.append(("all three stations", cost_db(total)))

    fig, axes = plt.subplots(2, 2, figsize=(9, 8))
    for ax, (title, img) in zip(axes.ravel(), panels):
        im = ax.imshow(img, origin="lower", extent=[gxs[0], gxs[-1], gxs[0], gxs[-1]], cmap="magma",
                       vmin=-30, vmax=0)
        ax.plot(*(np.asarray(stations) * KM).T, "c^", ms=7)
        ax.plot(0, 0, "w*", ms=10)
        ax.set(title=title, xlabel="x (km)", ylabel="y (km)")
    fig.colorbar(im, ax=axes, shrink=0.6, label="C(p) (dB below the maximum of the sum)")
    show(fig)
    """),
    md("""
    ### Zoomed to the emitter

    Around the emitter the cost is the product of the range mainlobes (bands about 470 m wide,
    perpendicular to each station's direction) and the broad bearing beams. The noise-free
    cost (left) peaks exactly at the emitter; with noise (right) the peak moves by metres (the
    bound of this geometry is 11.5 m), far below the grid spacing. `estimate` finds it with a grid search (FFT-tabulated delays,
    100 m spacing) followed by trust-region Newton steps on $\\log C$.
    """),
    code("""
    zoom = ((-1000.0, 1000.0), (-1000.0, 1000.0))
    zpts, (znx, zny) = grid_points(zoom, ZOOM_RES)
    zx = np.linspace(-1000.0, 1000.0, znx)
    p_hat = np.asarray(estimate(z, sc, bounds=map_bounds))
    print(f"estimate from the whole-map search: {p_hat.round(2)} m; error {np.linalg.norm(p_hat):.2f} m")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), sharey=True)
    for ax, data, title in [(axes[0], z_clean, "noise-free"), (axes[1], z, "one noisy realisation")]:
        c = np.asarray(dpd_cost(data, sc, zpts)).reshape(znx, zny).T
        im = ax.imshow(10 * np.log10(c / c.max()), origin="lower", extent=[zx[0], zx[-1], zx[0], zx[-1]],
                       cmap="magma", vmin=-20, vmax=0)
        ax.contour(zx, zx, 10 * np.log10(c / c.max()), levels=[-3.0], colors="c", linewidths=0.8)
        ax.plot(0, 0, "w*", ms=12, label="emitter")
        for l in range(L):  # directions to the stations
            d = np.asarray(stations[l]) / np.linalg.norm(np.asarray(stations[l]))
            ax.annotate("", xy=900 * d, xytext=600 * d, arrowprops=dict(arrowstyle="->", color="c"))
            ax.text(*(950 * d), f"{l + 1}", color="c", ha="center", va="center")
        ax.set(title=f"C(p), {title} (dB); cyan: -3 dB", xlabel="x (m)")
    axes[0].set_ylabel("y (m)")
    axes[1].plot(*p_hat, "gx", ms=10, mew=2, label="estimate")
    axes[1].legend(fontsize=8, loc="lower left")
    fig.colorbar(im, ax=axes, shrink=0.8)
    show(fig)
    """),
    md("""
    ## 3. Estimator accuracy and the bound

    Over many noise realisations the estimates scatter around the emitter; their RMSE (eq. 28),
    $\\sqrt{\\tfrac{1}{N}\\sum_k\\|\\hat{\\mathbf p}_k - \\mathbf p\\|^2}$, is bounded below by the
    Cramér–Rao bound $B = \\sqrt{\\operatorname{tr}\\,\\mathrm{CRLB}}$. The ellipses are the 1σ and
    2σ contours of the CRLB covariance. DPD is efficient here: its RMSE is at the bound, within
    the Monte-Carlo error of a few per cent.
    """),
    code("""
    search = ((-1000.0, 1000.0), (-1000.0, 1000.0))  # a region known to hold the emitter: faster than the map
    mc_key = jax.random.PRNGKey(7)
    keys = jax.random.split(mc_key, N_MC)
    p_mc = np.asarray(jax.jit(jax.vmap(lambda k: estimate(synthesize(k, sc), sc, bounds=search)))(keys))
    rmse_mc = np.sqrt(np.mean(np.sum((p_mc - np.asarray(world.emitter)) ** 2, -1)))
    rmse_api = float(rmse(mc_key, sc, N_MC, bounds=search))  # the same realisations, via the API
    cov = np.asarray(crlb_closed_form(sc))
    bound = float(error_bound(sc))
    print(f"RMSE over {N_MC} realisations: {rmse_mc:.2f} m (dpdjax.estimator.rmse: {rmse_api:.2f} m); "
          f"bound {bound:.2f} m; ratio {rmse_mc / bound:.3f}")

    evals, evecs = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([np.cos(t), np.sin(t)])
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(p_mc[:, 0], p_mc[:, 1], ".", ms=3, alpha=0.6, label=f"{N_MC} estimates")
    for n_sigma in (1, 2):
        ell = evecs @ (n_sigma * np.sqrt(evals)[:, None] * circle)
        ax.plot(ell[0], ell[1], "k-", lw=1.2 if n_sigma == 1 else 0.7, label=f"CRLB {n_sigma} sigma")
    ax.plot(0, 0, "r*", ms=12, label="emitter")
    ax.set(xlabel="x (m)", ylabel="y (m)", aspect="equal", title="estimates and the CRLB ellipses")
    ax.legend(fontsize=8)
    show(fig)
    """),
    md("""
    ## 4. The bound three ways (eq. 15, corrected)

    `crlb` is the corrected eq. 15 with explicit matrices: $\\bar{\\mathbf A} = \\bar{\\mathbf W}^{-1/2}\\Gamma\\mathbf H$,
    $\\boldsymbol\\Omega = \\mathbf P^\\perp_{\\bar{\\mathbf A}}\\bar{\\mathbf D}(\\mathbf I_2\\otimes\\mathbf b)$ and
    $\\mathrm{CRLB} = \\frac{1}{2K}[\\operatorname{Re}(\\boldsymbol\\Omega^H\\boldsymbol\\Omega)]^{-1}$. `crlb_fim` is the Slepian–Bangs Fisher information of `mean_signal`
    by `jax.jacfwd`. `crlb_closed_form` sums one rank-one bearing term and one rank-one range
    term per station; it is what `error_bound` uses, O(L) and differentiable. (The printed
    eq. 15 has the projector $\\mathbf P_{\\bar{\\mathbf A}}$ where $\\mathbf P^\\perp$ belongs and takes the
    real part after the inverse.)
    """),
    code("""
    for name, fn in [("eq. 15 (crlb)", crlb), ("Slepian-Bangs (crlb_fim)", crlb_fim),
                     ("closed form (crlb_closed_form)", crlb_closed_form)]:
        m = np.asarray(fn(sc))
        print(f"{name:32s} CRLB = [[{m[0, 0]:8.3f} {m[0, 1]:8.3f}] [{m[1, 0]:8.3f} {m[1, 1]:8.3f}]] m^2, "
              f"sqrt(trace) = {np.sqrt(np.trace(m)):.4f} m")
    print(f"error_bound(sc) = {float(error_bound(sc)):.4f} m")
    """),
    md("""
    ## 5. The bound as one station moves

    Fix stations 2 and 3 and move station 1 over the map. Everything that depends on its
    position follows it: the gain (path loss), the noise variance (the field), the array axis
    (broadside to the map centre) and the geometry. The information a station adds grows as
    $|b_\\ell|^2/\\sigma_\\ell^2 \\propto 1/(r_\\ell^2\\sigma_\\ell^2)$, so the bound is lowest next to the
    forbidden circle, and there in the gaps between the low-SNR clusters (green contours);
    among the gaps, the best is the one whose direction complements the other two stations.
    Inside a cluster station 1 adds almost nothing: the bound there is close to that of
    stations 2 and 3 alone, which is where station 1 stands now.
    """),
    code("""
    fixed = stations[1:]


    def bound_with_station1_at(x):  # x [2] m -> [] m
        return error_bound(world.scenario(jnp.concatenate([x[None], fixed], axis=0)))


    bx = np.linspace(-h, h, N_BOUND)
    bgx, bgy = np.meshgrid(bx, bx, indexing="xy")
    bpts = jnp.asarray(np.stack([bgx.ravel(), bgy.ravel()], -1))
    bmap = np.array(jax.jit(jax.vmap(bound_with_station1_at))(bpts)).reshape(N_BOUND, N_BOUND)
    bmap[~np.asarray(world.feasible(bpts)).reshape(N_BOUND, N_BOUND)] = np.nan
    i_best = np.nanargmin(bmap)
    best = np.array([bgx.ravel()[i_best], bgy.ravel()[i_best]])
    print(f"best position of station 1 on this grid: {best.round(0)} m, bound {np.nanmin(bmap):.2f} m")
    print(f"where it stands now: {float(bound_with_station1_at(stations[0])):.2f} m; "
          f"stations 2 and 3 alone: {float(error_bound(world.scenario(fixed))):.2f} m")

    nxs, nys, field = noise_field_grid(world, n=N_BOUND)


    def bound_panel(ax):
        im = ax.imshow(bmap, origin="lower", extent=[-h * KM, h * KM, -h * KM, h * KM], cmap="viridis_r",
                       norm=LogNorm())
        ax.contour(nxs * KM, nys * KM, field, levels=[3.0], colors="lime", linewidths=0.9)
        ax.plot(*(np.asarray(fixed) * KM).T, "r^", ms=8, label="stations 2, 3 (fixed)")
        ax.plot(*(best * KM), "wo", mfc="none", ms=10, mew=2, label="best station 1")
        ax.plot(0, 0, "k*", ms=10)
        ax.set(xlabel="x (km)", ylabel="y (km)")
        return im


    fig, ax = plt.subplots(figsize=(6, 5))
    im = bound_panel(ax)
    ax.set_title("error bound vs the position of station 1")
    ax.legend(fontsize=7, loc="upper right")
    fig.colorbar(im, ax=ax, label="B (m)")
    show(fig)
    """),
    md("""
    ## 6. Its gradient: `jax.grad` through the physics

    The bound is a differentiable function of the station position, through path loss, the
    noise field, the array orientation and the Fisher information, so `jax.grad` gives the
    direction in which moving station 1 improves the bound fastest. The arrows are
    $-\\nabla_{\\mathbf p_1}\\log B$ (unit length; colour: the magnitude, per km). First a check
    against central finite differences.
    """),
    code("""
    log_bound = lambda x: jnp.log(bound_with_station1_at(x))
    grad_fn = jax.jit(jax.grad(log_bound))
    x0 = jnp.array([3000.0, 2000.0])
    eps = 1.0  # m
    fd = np.array([(float(log_bound(x0 + eps * e)) - float(log_bound(x0 - eps * e))) / (2 * eps)
                   for e in jnp.eye(2)])
    print(f"d log B / d p1 at {np.asarray(x0)} m: jax.grad {np.asarray(grad_fn(x0))}, finite differences {fd} (1/m)")

    qx = np.linspace(-0.92 * h, 0.92 * h, N_QUIVER)
    qgx, qgy = np.meshgrid(qx, qx, indexing="xy")
    qpts = jnp.asarray(np.stack([qgx.ravel(), qgy.ravel()], -1))
    g = np.asarray(jax.vmap(grad_fn)(qpts))
    keep = np.asarray(world.feasible(qpts))
    mag = np.linalg.norm(g, axis=-1)
    unit = -g / np.maximum(mag, 1e-30)[:, None]

    fig, ax = plt.subplots(figsize=(6, 5))
    im = bound_panel(ax)
    q = ax.quiver(qgx.ravel()[keep] * KM, qgy.ravel()[keep] * KM, unit[keep, 0], unit[keep, 1],
                  np.log10(mag[keep] * 1e3), cmap="autumn", scale=28, width=0.004)
    fig.colorbar(q, ax=ax, label="log10 |grad log B| (1/km)")
    ax.set_title("-grad log B w.r.t. station 1 (jax.grad)")
    show(fig)
    """),
    md("""
    ## 7. Geometry optimisation through the bound

    `optimize_geometry(world, key, n_stations=L)` minimises $\\log B(\\mathbf p_1,\\dots,\\mathbf p_L)$ over
    all stations at once by projected Adam (positions in km, cosine learning-rate decay,
    projection onto the map minus the forbidden disc after every step) from many random
    starts in parallel, and returns the best start's geometry, its bound and `history`: the
    best bound over all starts after each step. On the true world it is the oracle baseline.
    On `world.empirical()`, the free-space model without the low-SNR regions (what GA and PSO
    see in the paper's Fig. 7), it reaches the analytic free-space optimum
    $B^* = 2/\\sqrt{L\\,\\eta(R)(A/R^2 + B)}$: all stations on the forbidden circle at balanced
    bearings.
    """),
    code("""
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    oracle = optimize_geometry(world, key, n_stations=L, n_starts=N_STARTS, steps=N_STEPS)
    empirical = optimize_geometry(world.empirical(), key, n_stations=L, n_starts=N_STARTS, steps=N_STEPS)
    print(f"optimize_geometry x2 ({N_STARTS} starts, {N_STEPS} steps): {time.perf_counter() - t0:.1f} s")
    b_star = float(analytic_optimum_bound(world.empirical(), L))
    b_emp_true = float(bound_of(world, empirical.stations))
    print(f"oracle (true world):        {float(oracle.bound):.3f} m")
    print(f"empirical model, own model: {float(empirical.bound):.3f} m (analytic free-space optimum {b_star:.3f} m)")
    print(f"empirical model, scored on the true world: {b_emp_true:.3f} m; "
          f"stations in low-SNR regions: {int(np.sum(np.asarray(world.in_low_snr(empirical.stations))))} of {L}")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    plot_map(axes[0], world, geometries={"oracle (true world)": np.asarray(oracle.stations),
                                         "empirical model": np.asarray(empirical.stations)},
             title="optimised geometries")
    axes[0].set(xlim=(-2.6, 2.6), ylim=(-2.6, 2.6))
    steps = np.arange(1, N_STEPS + 1)
    axes[1].plot(steps, np.asarray(oracle.history), label="oracle, on the true world")
    axes[1].plot(steps, np.asarray(empirical.history), label="empirical, on its own model")
    axes[1].axhline(b_star, color="k", ls="--", lw=0.8, label="analytic free-space optimum")
    axes[1].axhline(b_emp_true, color="C1", ls=":", label="empirical geometry on the true world")
    axes[1].set(xlabel="Adam step", ylabel="best bound so far (m)", yscale="log", title="history")
    axes[1].legend(fontsize=8)
    show(fig)
    """),
    md("""
    The free-space optimum is not unique: every rotation of the balanced geometry about the
    emitter has the same bound on the model, and which one the optimiser lands on depends on
    its starts. On the true world these rotations differ: wherever a station falls into a
    low-SNR cluster the bound rises well above the oracle's. A method blind to the noise field
    gets one of them at random (the README's baseline table, from other starts, has 2 of 3
    stations in low-SNR regions: the paper's Fig. 7 finding).
    """),
    code("""
    turn = np.deg2rad(np.arange(0.0, 360.0, 1.0))
    rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
    rel = np.asarray(empirical.stations - world.emitter)  # [L, 2]
    family = jnp.asarray(np.einsum("aij,lj->ali", rot, rel) + np.asarray(world.emitter))  # [angles, L, 2] m
    on_model, on_true = np.asarray(bound_of(world.empirical(), family)), np.asarray(bound_of(world, family))
    n_low = np.asarray(world.in_low_snr(family)).sum(-1)
    print(f"rotations with a station in a low-SNR region: {np.mean(n_low > 0):.0%}; bound on the true world: "
          f"median {np.median(on_true):.2f} m, worst {on_true.max():.2f} m (oracle {float(oracle.bound):.2f} m)")

    fig, ax = plt.subplots(figsize=(7, 3.8))
    deg = np.rad2deg(turn)
    ax.plot(deg, on_true, label="on the true world")
    ax.plot(deg, on_model, "k--", lw=1, label="on the free-space model")
    ax.axhline(float(oracle.bound), color="C2", ls=":", label="oracle")
    ax.fill_between(deg, 0, 1, where=n_low > 0, transform=ax.get_xaxis_transform(), color="green", alpha=0.15,
                    lw=0, label="a station in a low-SNR region")
    ax.set(xlabel="rotation of the free-space optimum about the emitter (deg)", ylabel="error bound (m)",
           yscale="log", xlim=(0, 360))
    ax.legend(fontsize=8)
    show(fig)
    """),
    md("""
    ### Three starts, step by step

    `optimize_geometry` keeps only the best bound per step, not the stations' paths. To watch
    the stations move, the same kind of update (Adam on $\\log B$ in km with cosine decay,
    then projection onto the feasible set) is written out below for three starts, each with
    all stations near one edge of the map, as the RL environment starts them. The stations
    run in towards the emitter, fan out around the forbidden disc and settle in the gaps
    between the low-SNR clusters. Each start ends in a local minimum of its own: in the full
    size the north start takes all three gaps and nearly matches the oracle, while from the
    east and the south two stations end in the same gap and the bound stays higher. This is
    why `optimize_geometry` runs many starts and keeps the best.
    """),
    code("""
    starts = jnp.array([[[-500.0, 4500.0], [0.0, 4500.0], [500.0, 4500.0]],  # north edge
                        [[4500.0, -500.0], [4500.0, 0.0], [4500.0, 500.0]],  # east edge
                        [[-500.0, -4500.0], [0.0, -4500.0], [500.0, -4500.0]]])  # south edge
    scale = 1000.0  # m per unit: Adam on km-sized parameters
    opt = optax.adam(optax.cosine_decay_schedule(0.1, N_STEPS, alpha=1e-3))
    loss = lambda x: jnp.log(error_bound(world.scenario(x * scale)))


    @jax.jit
    def descend(x0):  # [L, 2] km -> path [steps, L, 2] m
        def step(carry, _):
            x, state = carry
            upd, state = opt.update(jax.grad(loss)(x), state, x)
            x = world.project(optax.apply_updates(x, upd) * scale) / scale
            return (x, state), x
        _, path = jax.lax.scan(step, (x0, opt.init(x0)), None, length=N_STEPS)
        return path * scale


    paths = jax.vmap(descend)(starts / scale)  # [starts, steps, L, 2] m
    path_bounds = np.asarray(bound_of(world, paths))  # [starts, steps] m
    names = ["north start", "east start", "south start"]
    for name, b in zip(names, path_bounds):
        print(f"{name}: {b[0]:.2f} m after one step -> {b[-1]:.3f} m after {N_STEPS}")
    print(f"optimize_geometry, best of {N_STARTS} random starts: {float(oracle.bound):.3f} m")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    plot_map(axes[0], world, title="every step of three starts",
             trajectories={n: np.concatenate([st[None], p]) for n, st, p in zip(names, np.asarray(starts),
                                                                                 np.asarray(paths))})
    for i, b in enumerate(path_bounds):
        axes[1].plot(np.arange(1, N_STEPS + 1), b, color=f"C{i}", label=names[i])
    axes[1].axhline(float(oracle.bound), color="k", ls="--", lw=0.8, label="oracle (best of many starts)")
    axes[1].set(xlabel="Adam step", ylabel="error bound (m)", yscale="log", title="bound along each path")
    axes[1].legend(fontsize=8)
    show(fig)
    """),
    md("""
    **Summary.** Eq. 14 locates the emitter with an RMSE at the bound of eq. 15; the bound is a
    smooth, differentiable function of the geometry, so its gradient points every station to
    a better place and projected gradient descent finds the oracle geometry. Notebook 03 trains
    agents that learn to move there from their own signals, without knowing the noise field.
    """),
]

# ---------------------------------------------------------------------------------------
# 03: TRAINING AND POLICIES
# ---------------------------------------------------------------------------------------
NB03 = [
    md("""
    # 03 · Training the agents and reading their policies

    This notebook teaches the reinforcement-learning side of `dpdjax` (paper section 3 and
    Algorithm 1):

    1. training a preset with the command-line entry point (`dpdjax.cli.run`, the same code as
       `python -m dpdjax.train`), which writes checkpoints and metrics to a run directory;
    2. loading a run back (`load_run`) and rolling out the greedy policy (`evaluate`) on fixed
       evaluation starts, against the uniform random policy on the same starts;
    3. the stations' trajectories on the map, the error bound per step (the reward of eq. 27
       is $-\\log_{10}$ of it), how often stations stand in low-SNR regions, and the learning
       curve.

    The full size trains the `smoke` preset (about a minute on two CPU cores); the small size
    trains the `test` preset (seconds, and far too short to learn: its plots show the
    machinery, not a policy). The run goes to a fresh temporary directory, inside
    `DPDJAX_NOTEBOOK_OUT` when that is set; nothing is written to the repository.
    """ + SIZE_NOTE),
    code(SETUP),
    code("""
    import dataclasses
    import tempfile

    from dpdjax.baselines.gradient import optimize_geometry
    from dpdjax.cli import Args, load_run, run
    from dpdjax.physics import World
    from dpdjax.plotting import plot_map
    from dpdjax.train import PRESETS, evaluate

    PRESET = "test" if SMALL else "smoke"
    base = os.environ.get("DPDJAX_NOTEBOOK_OUT")
    if base:
        os.makedirs(base, exist_ok=True)
    out = tempfile.mkdtemp(prefix=f"dpdjax_{PRESET}_", dir=base or None)
    """),
    md("""
    ## 1. The preset

    A `TrainConfig` holds the static structure of training: the environment (L = 3 stations,
    episode length $t_{max}$, 25 actions: stay or move 100/300/800 m in 8 directions; the
    `paper` preset adds a 2000 m move), the
    number of parallel episodes per update, updates, epochs and network sizes. Presets are
    named configs; the paper's scenario is `paper` (about 10 minutes on two cores).
    """),
    code("""
    config = PRESETS[PRESET]
    env = config.env
    print(f"preset {PRESET!r}: L = {env.n_stations} stations (central: {env.central}), t_max = {env.t_max}, "
          f"{env.n_actions} actions")
    print(f"{config.n_envs} episodes per update x {config.n_updates} updates = "
          f"{config.n_envs * config.n_updates * env.t_max:,} env steps; "
          f"{config.n_epochs} epochs x {config.n_minibatches} minibatches; hidden {config.hidden}, "
          f"message size {config.message_dim}, advantage {config.advantage!r}, shaping {config.shaping}")
    """),
    md("""
    ## 2. Train

    Each update rolls out `n_envs` episodes in parallel (one `lax.scan` over the $t_{max}$
    steps, vmapped over episodes), then takes gradient steps on the actor loss (policy
    gradient with the counterfactual advantage of eqs. 24–26), the VDN TD loss
    ($Q_{tot} = \\sum_i Q_i$, eqs. 19–20) and the central station's information-bottleneck
    message loss (eqs. 21–23). Updates run in jitted chunks with an orbax checkpoint after
    each; `run` finally evaluates the greedy policy and writes `summary.json`.
    """),
    code("""
    t0 = time.perf_counter()
    summary = run(Args(out=out, preset=PRESET, progress=False))
    print(f"trained and evaluated in {time.perf_counter() - t0:.0f} s "
          f"({summary['env_steps']:,} env steps, training {summary['wall_time_s']:.0f} s)")
    for name in ("initial_bound_m", "random_bound_m", "final_bound_m", "final_stations_in_low_snr"):
        print(f"  {name:26s} {summary[name]:.3f}")
    print("files:", sorted(os.listdir(out)))
    """),
    md("""
    ## 3. Load the run and roll out the policy

    `load_run(directory)` rebuilds the `TrainConfig` from `config.json`, restores the newest
    readable checkpoint and reads the metrics rows. `evaluate(config, params)` rolls out the
    greedy policy and the uniform random policy on `eval_episodes` fixed starts (the same starts
    and noise for both). Trajectories are time-major: `traj.stations` is [T, N, L, 2] m after
    each step, `traj.bounds` [T, N] m, `traj.in_low_snr` [T, N, L].
    """),
    code("""
    config, runner, meta = load_run(out)
    print(f"loaded step {meta['step']} (seed {meta['seed']}, messages {'on' if meta['comm'] else 'off'}), "
          f"{len(meta['metrics'])} metrics rows")
    traj, rand = evaluate(config, runner.params)
    T, N, L, _ = traj.stations.shape
    print(f"greedy rollout: stations {traj.stations.shape}, bounds {traj.bounds.shape}")
    start_bounds = np.asarray(traj.prev_bounds[0])  # before the first move
    print(f"mean bound: start {start_bounds.mean():.2f} m, after {T} steps greedy "
          f"{float(traj.bounds[-1].mean()):.2f} m, random {float(rand.bounds[-1].mean()):.2f} m")
    """),
    md("""
    A reference for the final bound: the oracle geometry from gradient descent through the
    bound on the true world (notebook 02), which knows the noise field the agents do not see.
    """),
    code("""
    world = World.default()
    n_starts, n_steps = (8, 100) if SMALL else (64, 400)
    oracle = optimize_geometry(world, jax.random.PRNGKey(0), n_stations=L, n_starts=n_starts, steps=n_steps)
    print(f"oracle bound: {float(oracle.bound):.3f} m")
    """),
    md("""
    ## 4. Trajectories on the map

    Four evaluation episodes: the greedy policy (blue, markers at the final positions) and the
    random policy from the same starts (orange), with the oracle geometry (squares). Stations
    start within 500 m of a random edge and cannot stop inside the forbidden disc;
    `traj.stations` holds the positions after each step, so each line begins one move after
    the start.
    """),
    code("""
    episodes = [0, 1, 2, 3]
    fig, axes = plt.subplots(2, 2, figsize=(10, 9))
    for ax, n in zip(axes.ravel(), episodes):
        plot_map(ax, world, trajectories={"trained (greedy)": np.asarray(traj.stations[:, n]),
                                          "random": np.asarray(rand.stations[:, n])},
                 geometries={"oracle": np.asarray(oracle.stations)},
                 title=f"episode {n}: {float(traj.bounds[-1, n]):.2f} m vs random {float(rand.bounds[-1, n]):.2f} m")
    show(fig)
    """),
    md("""
    Where all evaluation episodes end: the final station positions of the greedy policy (dots,
    one colour per station) over the noise field, with the oracle geometry. After the `smoke`
    preset's minute of training (the full size) the agents have learned the first lesson of
    the bound, to walk straight in to the forbidden circle where path loss is lowest and to
    spread around it, but not yet the second: many end inside the low-SNR clusters on the
    ring (next section). The `paper` preset's longer training learns that too (README: 2.88 m
    against the oracle's 2.80 m, no station in a low-SNR region).
    """),
    code("""
    fig, ax = plt.subplots(figsize=(6, 5))
    plot_map(ax, world, geometries={"oracle": np.asarray(oracle.stations)}, title=f"final positions, {N} episodes")
    final = np.asarray(traj.stations[-1]) * KM  # [N, L, 2] km
    for l in range(L):
        ax.plot(final[:, l, 0], final[:, l, 1], ".", ms=4, alpha=0.6, color=f"C{l + 2}", label=f"station {l + 1}")
    ax.legend(fontsize=7, loc="upper right")
    show(fig)
    """),
    md("""
    ## 5. The bound per step

    The environment rewards each step with $r_t = -\\log_{10}(B_t / 1\\,\\mathrm m)$ (eq. 27 with the
    CRLB scalarised as $B = \\sqrt{\\operatorname{tr}\\,\\mathrm{CRLB}}$ and a log), so the return is the
    negative sum of log-bounds over the episode. Median and interquartile range over the
    evaluation episodes; on the right, the fraction of stations standing in a low-SNR region.
    """),
    code("""
    steps = np.arange(0, T + 1)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for tr, name, c in [(traj, "trained (greedy)", "C0"), (rand, "random", "C1")]:
        b = np.concatenate([start_bounds[None], np.asarray(tr.bounds)], 0)  # [T + 1, N]
        q25, q50, q75 = np.percentile(b, [25, 50, 75], axis=1)
        axes[0].plot(steps, q50, color=c, label=name)
        axes[0].fill_between(steps, q25, q75, color=c, alpha=0.25)
        axes[1].plot(steps[1:], np.asarray(tr.in_low_snr).mean(axis=(1, 2)), color=c, label=name)
    axes[0].axhline(float(oracle.bound), color="k", ls="--", lw=0.8, label="oracle geometry")
    axes[0].set(xlabel="step", ylabel="error bound (m)", yscale="log", title="bound per step (median, IQR)")
    axes[0].legend(fontsize=8)
    axes[1].set(xlabel="step", ylabel="fraction", ylim=(0, 1), title="stations in low-SNR regions")
    axes[1].legend(fontsize=8)
    show(fig)
    """),
    md("""
    ## 6. The learning curve

    `meta["metrics"]` holds one row per checkpointed chunk, each with per-update lists:
    the mean episode return of the training rollouts (the environment's unshaped reward),
    the mean final bound, the policy entropy and the losses. Training samples actions, so
    its final bound is worse than the greedy evaluation's.
    """),
    code("""
    rows = meta["metrics"]
    series = lambda name: np.concatenate([r[name] for r in rows])
    updates = np.arange(1, len(series("episode_return")) + 1)
    print("per-update metrics:", sorted(k for k, v in rows[0].items() if isinstance(v, list)))

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    fig.subplots_adjust(wspace=0.35)
    axes[0].plot(updates, series("episode_return"))
    axes[0].set(xlabel="update", ylabel="episode return", title="return (eq. 16, unshaped r_t)")
    axes[1].plot(updates, series("final_bound"), label="training rollouts (sampled)")
    axes[1].axhline(float(traj.bounds[-1].mean()), color="C0", ls="--", lw=0.8, label="greedy evaluation")
    axes[1].axhline(float(rand.bounds[-1].mean()), color="C1", ls="--", lw=0.8, label="random policy")
    axes[1].axhline(float(oracle.bound), color="k", ls="--", lw=0.8, label="oracle")
    axes[1].set(xlabel="update", ylabel="mean final bound (m)", yscale="log", title="final bound")
    axes[1].legend(fontsize=7)
    axes[2].plot(updates, series("entropy"))
    axes[2].set(xlabel="update", ylabel="entropy (nats)", title="policy entropy")
    show(fig)
    """),
    md("""
    **Next.** The paper's scenario trains with `python -m dpdjax.train --preset paper --out DIR`
    (add `--no-comm` for the naive agents without messages); `load_run(DIR)` and the cells above
    read it the same way. The README's results section compares it with the oracle and the
    GA/PSO baselines over five seeds.
    """),
]

NOTEBOOKS = {
    "01_world_and_signals": NB01,
    "02_dpd_and_crlb": NB02,
    "03_training_and_policies": NB03,
}


# ---------------------------------------------------------------------------------------
# BUILD AND EXECUTE
# ---------------------------------------------------------------------------------------
def build(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` without outputs, with stable cell ids (reviewable diffs)."""
    nb = nbformat.v4.new_notebook()
    nb.cells = copy.deepcopy(NOTEBOOKS[name])
    for i, cell in enumerate(nb.cells):
        cell.id = f"cell-{i:02d}"
    nb.metadata = {"kernelspec": dict(KERNELSPEC), "language_info": {"name": "python"}}
    nbformat.validate(nb)
    return nb


def kernel_manager(kernel_dir: str, env: dict):
    """A kernel manager for this interpreter (sys.executable), whatever kernels are installed."""
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    write_kernel_spec(os.path.join(kernel_dir, KERNEL_NAME), overrides={"env": env})
    ksm = KernelSpecManager(kernel_dirs=[kernel_dir], ensure_native_kernel=False)
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


def execute(nb: nbformat.NotebookNode, *, workdir: str, size: str) -> float:
    """Run ``nb`` in place with ``DPDJAX_NOTEBOOK_SIZE=size``; returns the wall time in s."""
    from nbclient import NotebookClient
    with tempfile.TemporaryDirectory(prefix="dpdjax_kernel_") as kernel_dir:
        km = kernel_manager(kernel_dir, {"DPDJAX_NOTEBOOK_SIZE": size})
        client = NotebookClient(nb, km=km, timeout=CELL_TIMEOUT_S, record_timing=False,
                                resources={"metadata": {"path": workdir}})
        t0 = time.perf_counter()
        client.execute()
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--execute", action="store_true", help="run each notebook and save its outputs")
    p.add_argument("--size", choices=("full", "small"), default="full", help="DPDJAX_NOTEBOOK_SIZE when executing")
    p.add_argument("--only", nargs="*", default=None, help="notebook name prefixes, e.g. 01 03")
    p.add_argument("--outdir", default=HERE, help="where to write the .ipynb files (default: notebooks/)")
    args = p.parse_args(argv)
    names = [n for n in NOTEBOOKS if args.only is None or any(n.startswith(o) for o in args.only)]
    if not names:
        print(f"error: --only {args.only} matches none of {list(NOTEBOOKS)}", file=sys.stderr)
        return 2
    if args.execute and args.size == "small" and os.path.realpath(args.outdir) == os.path.realpath(HERE):
        print("error: the committed notebooks hold full-size outputs; pass --outdir with --size small",
              file=sys.stderr)
        return 2
    os.makedirs(args.outdir, exist_ok=True)
    for name in names:
        nb = build(name)
        path = os.path.join(args.outdir, name + ".ipynb")
        if args.execute:
            wall = execute(nb, workdir=args.outdir, size=args.size)
            print(f"{name}: executed ({args.size}) in {wall:.1f} s")
        nbformat.write(nb, path)
        print(f"wrote {os.path.relpath(path)} ({os.path.getsize(path) / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
