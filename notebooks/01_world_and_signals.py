# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 · The world and its signals
#
# This notebook teaches the simulated world and the signal model that everything else in
# `dpdjax` builds on (`docs/design.md`, sections 2 and 6):
#
# 1. the paper's map (section 4.1): the emitter, the forbidden disc, and the low-SNR
#    regions of the noise field;
# 2. free-space path loss and the SNR per element per bin across the map;
# 3. the observations $z_\ell(j,k)$ of one station geometry (eqs. 1–11): their magnitudes
#    per frequency bin, the phase across the array (bearing) and across bins (delay);
# 4. the sufficient statistics $u_\ell(j)$ of the corrected eq. 12 and their exact
#    Gaussian distribution around the noise-free mean;
# 5. drawing $u_\ell(j)$ directly from that distribution (`sample_statistic`, what the
#    RL environment does) against full synthesis of all $K$ snapshots.
#
# Every number the text relies on is computed and printed by a cell; the text itself only
# describes what to look for.
#
# **Size switch.** The environment variable `DPDJAX_NOTEBOOK_SIZE` is `full` (default: the
# figures committed with this notebook) or `small` (coarse grids, few realisations, the
# shortest training preset: a fraction of the time; what the test suite runs).

# %%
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

# %%
from dpdjax.estimator import dpd_statistic, noise_estimate
from dpdjax.physics import SPEED_OF_LIGHT, World, mean_signal, sample_statistic, synthesize
from dpdjax.plotting import noise_field_grid, plot_map

N_GRID = 81 if SMALL else 201  # map grid per side
N_REAL = 300 if SMALL else 4000  # Monte-Carlo realisations

# %% [markdown]
# ## 1. The map
#
# `World.default()` is the environment of the paper's section 4.1: a square map with an
# isotropic emitter at the centre and a forbidden disc around it. The signal constants are
# chosen in `dpdjax/physics.py`: the carrier, a two-element half-wavelength array (an
# interferometer direction finder), $J$ frequency bins $\Delta f$ apart and $K$ time
# sections. The bin spacing keeps the delay period $c/\Delta f$ longer than the map's
# diagonal, so the position search of eq. 14 over the whole map is unambiguous; the cell
# prints the constants and checks that condition.

# %%
world = World.default()
J, K = world.waveform.shape
M = world.n_elements
df = float(world.freqs[1] - world.freqs[0])
mainlobe_m = SPEED_OF_LIGHT / (J * df)
period_m, diagonal_m = SPEED_OF_LIGHT / df, world.extent * np.sqrt(2)
print(f"map {world.extent * KM:.0f} km square, forbidden radius {world.forbidden_radius * KM:.1f} km, "
      f"emitter at {np.asarray(world.emitter)} m")
print(f"carrier {world.carrier_hz / 1e6:.0f} MHz (wavelength {world.wavelength:.3f} m), "
      f"M = {M} elements at half a wavelength")
print(f"J = {J} bins x {df / 1e3:.0f} kHz = {J * df / 1e3:.0f} kHz, K = {K} sections")
print(f"range mainlobe c/(J df) = {mainlobe_m:.0f} m; delay period c/df = {period_m * KM:.2f} km "
      f"{'>' if period_m > diagonal_m else '<='} diagonal {diagonal_m * KM:.2f} km "
      f"({'unambiguous' if period_m > diagonal_m else 'AMBIGUOUS'})")
print(f"SNR per element per bin at {world.ref_distance:.0f} m in a clear region: {float(world.snr_db):.0f} dB")

# %% [markdown]
# The geometry used in this notebook and the next: three stations, the first of them inside
# the low-SNR cluster that sits north-east of the forbidden disc (the table in section 4
# prints each station's noise rise).

# %%
stations = jnp.array([[1300.0, 600.0], [-2500.0, 1500.0], [-500.0, -3000.0]])  # [L, 2] m
L = stations.shape[0]

fig, ax = plt.subplots(figsize=(6, 5))
im = plot_map(ax, world, geometries={"stations": np.asarray(stations)}, title="World.default()")
for l, p in enumerate(np.asarray(stations) * KM):
    ax.annotate(f"  {l + 1}", p, color="C0", fontsize=11, weight="bold")
fig.colorbar(im, ax=ax, label="noise rise (dB)")
show(fig)

# %% [markdown]
# ## 2. The noise field: low-SNR regions
#
# The noise is spatially white with a per-station variance, eq. 10:
# $\mathbf W = \operatorname{diag}(\sigma_1^2,\dots,\sigma_L^2) \otimes \mathbf I_M$.
# The map sets $\sigma_\ell^2 = 10^{f(\mathbf p_\ell)/10}$, with $f$ (dB above the floor) a
# sum of anisotropic Gaussian bumps: the green regions of the paper's Fig. 3. A point is "in a
# low-SNR region" where the rise exceeds 3 dB (black contour, `World.in_low_snr`). Some
# clusters cut the ring of best positions just outside the forbidden disc and leave gaps
# between them; others lie on the approach from the edge. The profile on the right reads the
# field along the dashed circle of radius 1.3 km; the cell prints the clear arcs (the gaps)
# it finds there.

# %%
RING_M = 1300.0
xs, ys, field = noise_field_grid(world, n=N_GRID)
bearing = np.linspace(-180.0, 180.0, 721)
ring = RING_M * np.stack([np.cos(np.deg2rad(bearing)), np.sin(np.deg2rad(bearing))], -1)
ring_db = np.asarray(world.noise_db(jnp.asarray(ring)))


def clear_arcs(bearing_deg, blocked):
    """Runs of unblocked bearings on a closed circle (samples bearing_deg, last = first + 360):
    a list of (centre deg in [0, 360), width deg)."""
    b, m = bearing_deg[:-1], ~blocked[:-1]
    step = b[1] - b[0]
    if m.all():
        return [(0.0, 360.0)]
    s = int(np.argmin(m))  # start on a blocked sample, so no run wraps around
    m, b = np.roll(m, -s), np.roll(b, -s)
    arcs, i = [], 0
    while i < len(m):
        if m[i]:
            j = i
            while j < len(m) and m[j]:
                j += 1
            arcs.append(((b[i] + step * (j - i - 1) / 2) % 360.0, step * (j - i)))
            i = j
        else:
            i += 1
    return sorted(arcs)


gaps = clear_arcs(bearing, np.asarray(world.in_low_snr(jnp.asarray(ring))))
gap_centres = np.array([c for c, _ in gaps])
print(f"{len(gaps)} clear arcs (gaps) on the {RING_M * KM:.1f} km circle: "
      + ", ".join(f"centre {c:.0f} deg, {w:.0f} deg wide" for c, w in gaps))
if len(gaps) > 1:
    print("spacing between gap centres (deg):", np.round(np.diff(np.r_[gap_centres, gap_centres[0] + 360])))
i_peak = int(np.argmax(ring_db))
print(f"deepest point on the circle: {ring_db[i_peak]:.1f} dB at bearing {bearing[i_peak] % 360:.0f} deg")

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
for c in gap_centres:
    axes[1].axvline((c + 180.0) % 360.0 - 180.0, color="C2", lw=0.8, ls="--")
axes[1].set(xlabel="bearing from the emitter (deg)", ylabel="noise rise (dB)",
            title=f"along the {RING_M * KM:.1f} km circle (green: gap centres)", xlim=(-180, 180))
show(fig)

# %% [markdown]
# ## 3. Path loss and SNR across the map
#
# The channel gain follows free-space path loss (section 4.1),
# $|b_\ell| \propto \lambda_c / (4\pi d_\ell)$, normalised so that the SNR per element per bin,
# $|b_\ell|^2 |s|^2/\sigma_\ell^2$, is `world.snr_db` at `world.ref_distance` in a clear
# region (printed in section 1). `World.snr_db_at` adds the two effects:
# $-20\log_{10}(d/d_\mathrm{ref})$ from path loss and $-f(\mathbf p)$ from the noise field, so
# the contours of SNR become the irregular rings the paper describes. The coherent gain
# $JKM$ of the estimator (printed below) comes on top of this. The radial profiles on the
# right run through the first gap found above, through the cluster around station 1 (its
# bearing), and through the low-SNR bump farthest from the emitter.

# %%
gx, gy = np.meshgrid(xs, ys, indexing="xy")
snr_map = np.array(world.snr_db_at(jnp.asarray(np.stack([gx, gy], -1))))
snr_map[np.hypot(gx, gy) < world.forbidden_radius] = np.nan
print(f"coherent gain J K M = {J * K * M} ({10 * np.log10(J * K * M):.1f} dB)")

rel_centres = np.asarray(world.region_centres - world.emitter)
far = int(np.argmax(np.linalg.norm(rel_centres, axis=-1)))
profiles = [(float(gap_centres[0]) if len(gaps) else 0.0, "a gap"),
            (float(np.rad2deg(np.arctan2(*(np.asarray(stations[0] - world.emitter))[::-1]))), "via station 1"),
            (float(np.rad2deg(np.arctan2(rel_centres[far, 1], rel_centres[far, 0]))), "farthest bump")]

dist = np.linspace(world.forbidden_radius, world.half_extent, 400)
fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
im = axes[0].imshow(snr_map, origin="lower", extent=[xs[0] * KM, xs[-1] * KM, ys[0] * KM, ys[-1] * KM],
                    cmap="viridis")
cs = axes[0].contour(xs * KM, ys * KM, snr_map, levels=[-10, -5, 0, 5], colors="w", linewidths=0.7)
axes[0].clabel(cs, fmt="%d dB", fontsize=7)
axes[0].set(xlabel="x (km)", ylabel="y (km)", title="SNR per element per bin (dB)")
fig.colorbar(im, ax=axes[0])
for b_deg, name in profiles:
    line = dist[:, None] * np.array([np.cos(np.deg2rad(b_deg)), np.sin(np.deg2rad(b_deg))])
    axes[1].plot(dist * KM, np.asarray(world.snr_db_at(jnp.asarray(line))), label=f"{b_deg % 360:.0f} deg ({name})")
axes[1].plot(dist * KM, float(world.snr_db) - 20 * np.log10(dist / world.ref_distance), "k--", lw=0.8,
             label="free space")
axes[1].set(xlabel="distance from the emitter (km)", ylabel="SNR (dB)", title="radial profiles")
axes[1].legend(fontsize=8)
show(fig)

# %% [markdown]
# ## 4. One geometry as a `Scenario`
#
# `world.scenario(stations)` builds the `Scenario` of eqs. 1–11 for this geometry: the gains
# $b_\ell$ from path loss (with the carrier phase $-\kappa d_\ell$), the noise variances
# $\sigma_\ell^2$ from the field, and each two-element array broadside to the map centre.
# It is a differentiable function of `stations`, which notebook 02 uses.

# %%
sc = world.scenario(stations)
rng = np.linalg.norm(np.asarray(stations - world.emitter), axis=-1)
snr = np.asarray(world.snr_db_at(stations))
rise = np.asarray(world.noise_db(stations))
low = np.asarray(world.in_low_snr(stations))
gain, noise = np.abs(np.asarray(sc.gains)), np.asarray(sc.noise_var)
axis_deg = np.rad2deg(np.asarray(sc.array_angles))
print("station   range (m)   |b_l|   sigma_l^2   noise rise (dB)   low-SNR   SNR (dB)   array axis (deg)")
for l in range(L):
    print(f"{l + 1:>7} {rng[l]:>11.0f} {gain[l]:>7.2f} {noise[l]:>11.2f} {rise[l]:>17.1f} {str(low[l]):>9}"
          f" {snr[l]:>10.1f} {axis_deg[l]:>18.1f}")

# %% [markdown]
# ## 5. Synthesised observations (eq. 2)
#
# In bin $j$ and time section $k$ station $\ell$ receives (eq. 2, one emitter, with the noise
# of eqs. 9–10)
#
# $$\mathbf z_\ell(j,k) = b_\ell\,\mathbf a_\ell(\mathbf p)\,e^{-i\omega_j\tau_\ell(\mathbf p)}\,s(j,k)
# + \mathbf n_\ell(j,k), \qquad \mathbf n_\ell \sim \mathcal{CN}(0, \sigma_\ell^2 \mathbf I_M),$$
#
# with a known unit-modulus waveform $s(j,k)$. `synthesize(key, sc)` draws $\mathbf z$
# ([L, J, K, M]); `mean_signal(sc)` is its noise-free mean. Compare each station's $|z|$
# with its noise standard deviation (dashed): a station in a low-SNR region is buried in
# noise, one in the clear stands out of it, by the SNRs of the table above.

# %%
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

# %% [markdown]
# ### Phase across the array: the bearing
#
# The steering vector $\mathbf a_\ell(\mathbf p)[m] = e^{i\kappa d_m \cos\theta_\ell}$ of a
# half-wavelength two-element array puts a phase difference $\pi\cos\theta_\ell$ between the
# elements, the same in every bin and section; $\theta_\ell$ is the angle between the array
# axis and the direction to the emitter. The map turns every array broadside to its centre,
# which is where the emitter is, so the noise-free difference is zero (left panel). To see
# the interferometer at work, station 2's array is also turned off broadside
# (`world.scenario(stations, array_angles=...)`; the turns are in the panel titles). The
# histograms are the measured differences $\arg(z_{\ell,2}\,\bar z_{\ell,1})$ over all
# $(j,k)$; the black line is the noise-free value. A two-element array measures only
# $\cos\theta$: it cannot tell front from back.

# %%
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

# %% [markdown]
# ## 6. The sufficient statistics (eq. 12, corrected)
#
# With the waveform known, the least-squares estimate of $b_\ell\boldsymbol\gamma_\ell(j)$,
# $\boldsymbol\gamma_\ell(j) = \mathbf a_\ell(\mathbf p)e^{-i\omega_j\tau_\ell(\mathbf p)}$ (station
# $\ell$'s block of $\Gamma(j)$, eq. 8), is
#
# $$\mathbf u_\ell(j) = \frac{1}{S_j}\sum_k \bar s(j,k)\,\mathbf z_\ell(j,k), \qquad S_j = \sum_k |s(j,k)|^2 .$$
#
# This is eq. 12 read as $\mathbf U(j) = \mathbf Z_{zv}(j)\mathbf Z_{vv}^{-1}(j)$ (the printed
# $\mathbf Z^H_{vz}$ is a typo; `docs/design.md` section 3). By eq. 11 the noise is
# uncorrelated with the waveform, and exactly, for Gaussian noise,
#
# $$\mathbf u_\ell(j) \sim \mathcal{CN}\big(b_\ell\boldsymbol\gamma_\ell(j),\; \sigma_\ell^2/S_j\,\mathbf I_M\big),$$
#
# independent over $(\ell, j)$. The $K$ snapshots collapse into one vector per bin, with
# the SNR raised by $S_j = K$. `dpd_statistic(z, sc)` computes it; applied to the noise-free
# `mean_signal` it returns the mean $b_\ell\boldsymbol\gamma_\ell(j)$.
#
# In the complex plane the noise-free means of the $J$ bins lie on a circle of radius
# $|b_\ell|$ (the phase turns with the bin, by the delay); the statistics scatter around
# them with standard deviation $\sigma_\ell/\sqrt{S_j}$ (dashed circles).

# %%
u = dpd_statistic(z, sc)  # [L, J, M]
u_mean = dpd_statistic(mu, sc)  # b_l gamma_l(j)
s_j = np.asarray(jnp.sum(jnp.abs(sc.waveform) ** 2, axis=-1))  # S_j = K here
std_u = np.sqrt(np.asarray(sc.noise_var)[:, None] / s_j[None, :])  # [L, J]
print(f"S_j: min {s_j.min():.3f}, max {s_j.max():.3f} (K = {K})")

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

# %% [markdown]
# ### Phase across bins: the delay
#
# Dividing out the mean's carrier phase, the phase of $\mathbf u_\ell(j)$ falls linearly with
# the bin frequency, $-\omega_j\tau_\ell$: its slope is the time of arrival, which is where the
# range information of the model comes from (the waveform includes the transmit time). A
# straight-line fit to the noisy phases of one realisation recovers the range of the stations
# in the clear to a small fraction of the range mainlobe; a station in a low-SNR region
# gives mostly noise. The cell prints each fit's error against the mainlobe width.

# %%
ref = np.asarray(u_mean[:, J // 2, 0])  # the centre bin's phase as reference
fig, ax = plt.subplots(figsize=(6, 4))
for l in range(L):
    ph = np.unwrap(np.angle(np.asarray(u[l, :, 0]) * np.conj(ref[l])))
    ph0 = np.unwrap(np.angle(np.asarray(u_mean[l, :, 0]) * np.conj(ref[l])))
    slope = np.polyfit(2 * np.pi * np.asarray(world.freqs), ph, 1)[0]
    fitted = -slope * SPEED_OF_LIGHT
    print(f"station {l + 1} (SNR {snr[l]:5.1f} dB): range {rng[l]:.0f} m, fitted {fitted:.0f} m, "
          f"error {fitted - rng[l]:+.0f} m = {abs(fitted - rng[l]) / mainlobe_m:.2f} mainlobes ({mainlobe_m:.0f} m)")
    ax.plot(f_khz, ph0, "-", color=f"C{l}", lw=1)
    ax.plot(f_khz, ph, ".", color=f"C{l}", label=f"station {l + 1}: range {rng[l]:.0f} m, fitted {fitted:.0f} m")
ax.set(xlabel="bin frequency (kHz)", ylabel="phase of u_l(j) (rad, unwrapped)",
       title="phase across the band = -omega_j tau_l")
ax.legend(fontsize=7)
show(fig)

# %% [markdown]
# ### The distribution over many realisations
#
# Standardised by the mean and the predicted standard deviation,
# $\mathbf e = (\mathbf u - b\boldsymbol\gamma)\sqrt{S_j}/\sigma_\ell$ should be
# $\mathcal{CN}(0, 1)$: real and imaginary parts $\mathcal N(0, 1/2)$. The residual of the
# least-squares fit gives each station its own noise estimate from the data alone
# (`noise_estimate`), $\hat\sigma_\ell^2 = \sum_{jkm}|z - s u|^2/((K-1)JM)$, distributed as
# $\sigma_\ell^2\,\Gamma((K-1)JM, 1)/((K-1)JM)$ and independent of $\mathbf u$.

# %%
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
print(f"{N_REAL} realisations of full synthesis")
print("E|e|^2 per station (1 expected):", np.round(np.mean(np.abs(e_syn) ** 2, axis=(0, 2, 3)), 3))
print("mean sigma_hat^2 / sigma^2 per station (1 expected):",
      np.round(np.asarray(jnp.mean(s2_syn / sc.noise_var, axis=0)), 3))

# %% [markdown]
# ## 7. Exact-distribution sampling against full synthesis
#
# Because $(\mathbf u, \hat\sigma^2)$ has the closed-form distribution above, the RL
# environment never synthesises the $K$ snapshots: `sample_statistic(key, sc)` draws
# $\mathbf u$ and $\hat\sigma^2$ directly, $O(LJM)$ random numbers instead of $O(LJKM)$ and
# no projection. Both routes give the same distribution (also a test in `tests/`); the
# second cell times them.

# %%
u_ex, s2_ex = exact_sampling(keys)
e_ex = standardise(u_ex)
dof = (K - 1) * J * M
print("E|e|^2 per station, exact sampling (1 expected):", np.round(np.mean(np.abs(e_ex) ** 2, axis=(0, 2, 3)), 3))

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


# %%
def best_time(fn, n_repeat=5):
    fn(keys)[0].block_until_ready()  # compiled above; one warm call
    times = []
    for _ in range(n_repeat):
        t0 = time.perf_counter()
        fn(keys)[0].block_until_ready()
        times.append(time.perf_counter() - t0)
    return min(times)


t_syn, t_ex = best_time(full_synthesis), best_time(exact_sampling)
print(f"{N_REAL} realisations on {jax.devices()[0].platform}: full synthesis {t_syn * 1e3:.1f} ms, "
      f"exact sampling {t_ex * 1e3:.1f} ms ({t_syn / t_ex:.1f}x faster)")

# %% [markdown]
# **Summary.** The world is a map with path loss and a noise field; a geometry turns into a
# `Scenario`; its observations reduce exactly to one Gaussian vector per station and bin.
# Notebook 02 finds the emitter from these statistics (eq. 14) and asks how well any
# estimator can do (eq. 15).
