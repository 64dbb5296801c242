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
# # 02 · DPD cost surfaces and the Cramér–Rao bound
#
# This notebook teaches how the emitter is located and how well it can be
# (`docs/design.md`, sections 3–5):
#
# 1. the direct position determination (DPD) cost of eq. 14 over the map, station by station
#    and combined, and zoomed to the emitter;
# 2. the estimator (`estimate`) and its Monte-Carlo RMSE (eq. 28) against the error bound;
# 3. the Cramér–Rao bound (corrected eq. 15) by three routes that agree;
# 4. the bound as a map, when one station moves and the others stay put, and its gradient
#    by `jax.grad` as a vector field;
# 5. gradient-based geometry optimisation through the bound (`optimize_geometry`), step by
#    step, on the true world and on the empirical free-space model (the paper's Fig. 7).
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
import optax
from matplotlib.colors import LogNorm

from dpdjax.baselines.common import bound_of
from dpdjax.baselines.gradient import analytic_optimum_bound, optimize_geometry
from dpdjax.crlb import crlb, crlb_closed_form, crlb_fim, error_bound
from dpdjax.estimator import DEFAULT_RESOLUTION, dpd_cost, estimate, grid_points, rmse
from dpdjax.physics import SPEED_OF_LIGHT, World, mean_signal, synthesize
from dpdjax.plotting import noise_field_grid, plot_map

MAP_RES = 200.0 if SMALL else 40.0  # m, cost-surface grid over the whole map
ZOOM_RES = 40.0 if SMALL else 8.0  # m, zoom of +-1 km around the emitter
N_MC = 48 if SMALL else 400  # Monte-Carlo realisations of the estimator
N_BOUND = 41 if SMALL else 161  # bound map grid per side
N_QUIVER = 11 if SMALL else 21  # gradient field grid per side
N_STARTS, N_STEPS = (8, 100) if SMALL else (64, 400)  # optimize_geometry

# %% [markdown]
# ## 1. Geometry and data
#
# The geometry of notebook 01: station 1 in the low-SNR cluster north-east of the forbidden
# disc, stations 2 and 3 in the clear. One realisation of the observations $\mathbf z$ (eq. 2).

# %%
world = World.default()
stations = jnp.array([[1300.0, 600.0], [-2500.0, 1500.0], [-500.0, -3000.0]])  # [L, 2] m
L = stations.shape[0]
sc = world.scenario(stations)
z = synthesize(jax.random.PRNGKey(0), sc)
z_clean = mean_signal(sc)
h = world.half_extent
map_bounds = ((-h, h), (-h, h))
J = sc.freqs.shape[0]
mainlobe_m = SPEED_OF_LIGHT / (J * float(sc.freqs[1] - sc.freqs[0]))
bound = float(error_bound(sc))
print(f"error bound of this geometry: {bound:.2f} m; stations in low-SNR regions: "
      f"{np.asarray(world.in_low_snr(stations)).tolist()}")
print(f"range mainlobe c/(J df) = {mainlobe_m:.0f} m")

# %% [markdown]
# ## 2. The DPD cost (eq. 14, corrected)
#
# With the gains $b_\ell$ concentrated out, the maximum-likelihood position maximises
#
# $$C(\mathbf p) = \sum_{\ell=1}^L \sigma_\ell^{-2}\,\Big|\sum_{j=1}^J S_j\,e^{+i\omega_j\tau_\ell(\mathbf p)}\,
# \mathbf a_\ell^H(\mathbf p)\,\mathbf u_\ell(j)\Big|^2 \qquad\text{(eq. 14)}$$
#
# (the paper's "$e^{j\omega\tau}$" is $e^{+i\omega\tau}$; with non-constant $S_j$ the bins are
# weighted by $S_j$; `docs/design.md` section 3). Each station's term is a beam in range and
# bearing: the delay sum is sharp in range (mainlobe $c/(J\Delta f)$ wide, printed above)
# and the two-element array is broad in bearing and cannot tell front from back. One station
# draws a ring, two give crossings, three a single peak. `dpd_cost(z, sc, points)` evaluates
# $C$; below, each station's term alone (the scenario cut to that station) and the sum, in dB
# below the sum's maximum.

# %%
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

# %% [markdown]
# ### Zoomed to the emitter
#
# Around the emitter the cost is the product of the range mainlobes (bands one mainlobe
# wide, perpendicular to each station's direction) and the broad bearing beams. The
# noise-free cost (left) peaks exactly at the emitter; with noise (right) the peak moves by
# an amount of the order of the bound of this geometry, far below the grid spacing of the
# search (both printed below). `estimate` finds it with a grid search (FFT-tabulated delays)
# followed by trust-region Newton steps on $\log C$.

# %%
zoom = ((-1000.0, 1000.0), (-1000.0, 1000.0))
zpts, (znx, zny) = grid_points(zoom, ZOOM_RES)
zx = np.linspace(-1000.0, 1000.0, znx)
p_hat = np.asarray(estimate(z, sc, bounds=map_bounds))
err = float(np.linalg.norm(p_hat - np.asarray(world.emitter)))
print(f"estimate from the whole-map search: {p_hat.round(2)} m; error {err:.2f} m "
      f"(bound {bound:.2f} m; search grid {DEFAULT_RESOLUTION:.0f} m; range mainlobe {mainlobe_m:.0f} m)")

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

# %% [markdown]
# ## 3. Estimator accuracy and the bound
#
# Over many noise realisations the estimates scatter around the emitter; their RMSE (eq. 28),
# $\sqrt{\tfrac{1}{N}\sum_k\|\hat{\mathbf p}_k - \mathbf p\|^2}$, is bounded below by the
# Cramér–Rao bound $B = \sqrt{\operatorname{tr}\,\mathrm{CRLB}}$. The ellipses are the 1σ and
# 2σ contours of the CRLB covariance. An efficient estimator has RMSE/bound = 1; the cell
# prints the ratio with its Monte-Carlo standard error, so the two can be compared.

# %%
search = ((-1000.0, 1000.0), (-1000.0, 1000.0))  # a region known to hold the emitter: faster than the map
mc_key = jax.random.PRNGKey(7)
keys = jax.random.split(mc_key, N_MC)
p_mc = np.asarray(jax.jit(jax.vmap(lambda k: estimate(synthesize(k, sc), sc, bounds=search)))(keys))
sq_err = np.sum((p_mc - np.asarray(world.emitter)) ** 2, -1)
rmse_mc = np.sqrt(np.mean(sq_err))
rmse_se = np.std(sq_err) / np.sqrt(N_MC) / (2 * rmse_mc)  # delta method: se of sqrt(mean)
rmse_api = float(rmse(mc_key, sc, N_MC, bounds=search))  # the same realisations, via the API
cov = np.asarray(crlb_closed_form(sc))
print(f"RMSE over {N_MC} realisations: {rmse_mc:.2f} +- {rmse_se:.2f} m (dpdjax.estimator.rmse: {rmse_api:.2f} m)")
print(f"bound {bound:.2f} m; RMSE / bound = {rmse_mc / bound:.3f} +- {rmse_se / bound:.3f} "
      f"({abs(rmse_mc / bound - 1) / (rmse_se / bound):.1f} standard errors from 1)")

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

# %% [markdown]
# ## 4. The bound three ways (eq. 15, corrected)
#
# `crlb` is the corrected eq. 15 with explicit matrices: $\bar{\mathbf A} = \bar{\mathbf W}^{-1/2}\Gamma\mathbf H$,
# $\boldsymbol\Omega = \mathbf P^\perp_{\bar{\mathbf A}}\bar{\mathbf D}(\mathbf I_2\otimes\mathbf b)$ and
# $\mathrm{CRLB} = \frac{1}{2K}[\operatorname{Re}(\boldsymbol\Omega^H\boldsymbol\Omega)]^{-1}$. `crlb_fim` is the Slepian–Bangs Fisher information of `mean_signal`
# by `jax.jacfwd`. `crlb_closed_form` sums one rank-one bearing term and one rank-one range
# term per station; it is what `error_bound` uses, O(L) and differentiable. (The printed
# eq. 15 has the projector $\mathbf P_{\bar{\mathbf A}}$ where $\mathbf P^\perp$ belongs and takes the
# real part after the inverse; `docs/design.md` section 4.)

# %%
routes = {}
for name, fn in [("eq. 15 (crlb)", crlb), ("Slepian-Bangs (crlb_fim)", crlb_fim),
                 ("closed form (crlb_closed_form)", crlb_closed_form)]:
    m = routes[name] = np.asarray(fn(sc))
    print(f"{name:32s} CRLB = [[{m[0, 0]:8.3f} {m[0, 1]:8.3f}] [{m[1, 0]:8.3f} {m[1, 1]:8.3f}]] m^2, "
          f"sqrt(trace) = {np.sqrt(np.trace(m)):.4f} m")
ref = routes["closed form (crlb_closed_form)"]
worst = max(np.max(np.abs(m - ref)) / np.max(np.abs(ref)) for m in routes.values())
print(f"error_bound(sc) = {float(error_bound(sc)):.4f} m; largest difference between routes: "
      f"{worst:.1e} of the largest entry")

# %% [markdown]
# ## 5. The bound as one station moves
#
# Fix stations 2 and 3 and move station 1 over the map. Everything that depends on its
# position follows it: the gain (path loss), the noise variance (the field), the array axis
# (broadside to the map centre) and the geometry. The information a station adds grows as
# $|b_\ell|^2/\sigma_\ell^2 \propto 1/(r_\ell^2\sigma_\ell^2)$, so the bound is lowest next to the
# forbidden circle, and there in the gaps between the low-SNR clusters (green contours);
# among the gaps, the best is the one whose direction complements the other two stations.
# Inside a cluster station 1 adds little: compare the bound where it stands now with that
# of stations 2 and 3 alone (printed below).

# %%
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
best_rel = best - np.asarray(world.emitter)
print(f"best position of station 1 on this grid: {best.round(0)} m ({np.linalg.norm(best_rel):.0f} m from the "
      f"emitter at bearing {np.rad2deg(np.arctan2(best_rel[1], best_rel[0])) % 360:.0f} deg; in a low-SNR region: "
      f"{bool(world.in_low_snr(jnp.asarray(best)))}), bound {np.nanmin(bmap):.2f} m")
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

# %% [markdown]
# ## 6. Its gradient: `jax.grad` through the physics
#
# The bound is a differentiable function of the station position, through path loss, the
# noise field, the array orientation and the Fisher information, so `jax.grad` gives the
# direction in which moving station 1 improves the bound fastest. The arrows are
# $-\nabla_{\mathbf p_1}\log B$ (unit length; colour: the magnitude, per km). First a check
# against central finite differences.

# %%
log_bound = lambda x: jnp.log(bound_with_station1_at(x))
grad_fn = jax.jit(jax.grad(log_bound))
x0 = jnp.array([3000.0, 2000.0])
eps = 1.0  # m
fd = np.array([(float(log_bound(x0 + eps * e)) - float(log_bound(x0 - eps * e))) / (2 * eps)
               for e in jnp.eye(2)])
g0 = np.asarray(grad_fn(x0))
print(f"d log B / d p1 at {np.asarray(x0)} m: jax.grad {g0}, finite differences {fd} (1/m); "
      f"relative difference {np.linalg.norm(g0 - fd) / np.linalg.norm(g0):.1e}")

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

# %% [markdown]
# ## 7. Geometry optimisation through the bound
#
# `optimize_geometry(world, key, n_stations=L)` minimises $\log B(\mathbf p_1,\dots,\mathbf p_L)$ over
# all stations at once by projected Adam (positions in km, cosine learning-rate decay,
# projection onto the map minus the forbidden disc after every step) from many random
# starts in parallel, and returns the best start's geometry, its bound and `history`: the
# best bound over all starts after each step. On the true world it is the oracle baseline.
# On `world.empirical()`, the free-space model without the low-SNR regions (what GA and PSO
# see in the paper's Fig. 7), the optimum is known analytically,
# $B^* = 2/\sqrt{L\,\eta(R)(A/R^2 + B)}$: all stations on the forbidden circle at balanced
# bearings (`docs/design.md` section 5). The cell prints how close the optimiser gets to it.

# %%
key = jax.random.PRNGKey(0)
t0 = time.perf_counter()
oracle = optimize_geometry(world, key, n_stations=L, n_starts=N_STARTS, steps=N_STEPS)
empirical = optimize_geometry(world.empirical(), key, n_stations=L, n_starts=N_STARTS, steps=N_STEPS)
print(f"optimize_geometry x2 ({N_STARTS} starts, {N_STEPS} steps): {time.perf_counter() - t0:.1f} s")
b_star = float(analytic_optimum_bound(world.empirical(), L))
b_emp_true = float(bound_of(world, empirical.stations))
print(f"oracle (true world):        {float(oracle.bound):.3f} m")
print(f"empirical model, own model: {float(empirical.bound):.3f} m = {float(empirical.bound) / b_star:.4f} x "
      f"the analytic free-space optimum {b_star:.3f} m")
print(f"empirical model, scored on the true world: {b_emp_true:.3f} m = {b_emp_true / float(oracle.bound):.2f} x "
      f"the oracle; stations in low-SNR regions: "
      f"{int(np.sum(np.asarray(world.in_low_snr(empirical.stations))))} of {L}")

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

# %% [markdown]
# The free-space optimum is not unique: every rotation of the balanced geometry about the
# emitter has the same bound on the model, and which one the optimiser lands on depends on
# its starts. On the true world these rotations differ: wherever a station falls into a
# low-SNR cluster the bound rises above the oracle's. A method blind to the noise field gets
# one of them at random, which is the paper's Fig. 7 finding (and the README's baseline
# table). The cell prints how many rotations put a station in a low-SNR region and what
# they cost.

# %%
turn = np.deg2rad(np.arange(0.0, 360.0, 1.0))
rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
rel = np.asarray(empirical.stations - world.emitter)  # [L, 2]
family = jnp.asarray(np.einsum("aij,lj->ali", rot, rel) + np.asarray(world.emitter))  # [angles, L, 2] m
on_model, on_true = np.asarray(bound_of(world.empirical(), family)), np.asarray(bound_of(world, family))
n_low = np.asarray(world.in_low_snr(family)).sum(-1)
print(f"rotations with a station in a low-SNR region: {np.mean(n_low > 0):.0%}; bound on the true world: "
      f"best {on_true.min():.2f} m, median {np.median(on_true):.2f} m, worst {on_true.max():.2f} m "
      f"(oracle {float(oracle.bound):.2f} m); on the model: {on_model.min():.3f} to {on_model.max():.3f} m")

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

# %% [markdown]
# ### Three starts, step by step
#
# `optimize_geometry` keeps only the best bound per step, not the stations' paths. To watch
# the stations move, a plain version of its update (Adam on $\log B$ in km with cosine
# decay, then projection onto the feasible set; without its active-set filtering of the
# gradient) is written out below for three starts, each with all stations near one edge of
# the map, as the RL environment starts them. The stations run in towards the emitter, fan
# out around the forbidden disc and settle near the gaps between the low-SNR clusters. Each
# start ends in a local minimum of its own: the cell prints the final bearings of the
# stations seen from the emitter (a balanced geometry spaces them 360°/L apart) and how far
# above the oracle each start ends. This is why `optimize_geometry` runs many starts and
# keeps the best.

# %%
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
final_rel = np.asarray(paths[:, -1] - world.emitter)  # [starts, L, 2] m
final_bearing = np.sort(np.rad2deg(np.arctan2(final_rel[..., 1], final_rel[..., 0])) % 360.0, axis=-1)
spacing = np.diff(np.concatenate([final_bearing, final_bearing[:, :1] + 360.0], -1), axis=-1)  # [starts, L] deg
final_low = np.asarray(world.in_low_snr(paths[:, -1])).sum(-1)
names = ["north start", "east start", "south start"]
for name, b, brg, sp, n_l in zip(names, path_bounds, final_bearing, spacing, final_low):
    print(f"{name}: {b[0]:.2f} m after one step -> {b[-1]:.3f} m after {N_STEPS} "
          f"({b[-1] / float(oracle.bound):.2f} x the oracle); final bearings {np.round(brg).astype(int).tolist()} deg, "
          f"smallest spacing {sp.min():.0f} deg, {n_l} in low-SNR regions")
orc_rel = np.asarray(oracle.stations - world.emitter)
print(f"optimize_geometry, best of {N_STARTS} random starts: {float(oracle.bound):.3f} m; its bearings "
      f"{np.sort(np.round(np.rad2deg(np.arctan2(orc_rel[:, 1], orc_rel[:, 0])) % 360).astype(int)).tolist()} deg "
      f"(balanced spacing {360 / L:.0f} deg)")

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

# %% [markdown]
# **Summary.** Eq. 14 locates the emitter with an RMSE close to the bound of eq. 15
# (section 3 prints how close); the bound is a smooth, differentiable function of the
# geometry, so its gradient points every station to a better place and projected gradient
# descent from many starts finds the oracle geometry. Notebook 03 trains agents that learn
# to move there from their own signals, without knowing the noise field.
