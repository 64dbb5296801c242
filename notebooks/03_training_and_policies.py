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
# # 03 · Training the agents and reading their policies
#
# This notebook teaches the reinforcement-learning side of `dpdjax` (paper section 3 and
# Algorithm 1; `docs/design.md` sections 6 and 7):
#
# 1. training a preset with the command-line entry point (`dpdjax.cli.run`, the same code as
#    `python -m dpdjax.train`), which writes checkpoints and metrics to a run directory;
# 2. loading a run back (`dpdjax.runio.load_run`) and rolling out the greedy policy
#    (`dpdjax.evaluation.evaluate`) on fixed evaluation starts, against the uniform random
#    policy on the same starts;
# 3. the stations' trajectories on the map, the error bound per step (the reward of eq. 27
#    is $-\log_{10}$ of it), how often stations stand in low-SNR regions, and the learning
#    curve.
#
# The full size trains the `smoke` preset, the small size the `test` preset (far too short
# to learn: its plots show the machinery, not a policy); section 1 prints what each preset
# is. The run goes to a fresh temporary directory, inside `DPDJAX_NOTEBOOK_OUT` when that is
# set; nothing is written to the repository. Every number the text relies on is computed
# and printed by a cell.
#
# **Size switch.** The environment variable `DPDJAX_NOTEBOOK_SIZE` is `full` (default: the
# figures committed with this notebook) or `small` (coarse grids, few realisations, the
# shortest training preset: a fraction of the time; what the test suite runs).

# %%
import io
import os
import time

import jax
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
import tempfile

from dpdjax.baselines.gradient import optimize_geometry
from dpdjax.cli import Args, run
from dpdjax.config import PRESETS
from dpdjax.evaluation import CLUMP_M, evaluate, min_separation, summarize
from dpdjax.physics import World
from dpdjax.plotting import plot_map
from dpdjax.runio import load_run, metrics_arrays

PRESET = "test" if SMALL else "smoke"
base = os.environ.get("DPDJAX_NOTEBOOK_OUT")
if base:
    os.makedirs(base, exist_ok=True)
out = tempfile.mkdtemp(prefix=f"dpdjax_{PRESET}_", dir=base or None)

# %% [markdown]
# ## 1. The preset
#
# A `TrainConfig` (`dpdjax.config`) holds the static structure of training: the environment
# (the number of stations, the episode length $t_{max}$, the actions: stay, or move one of
# the `distances` in one of `n_directions` directions), the number of parallel episodes per
# update, updates, epochs and network sizes. The traced hyperparameters (learning rate,
# discount, loss weights) are an `HParams`. A `Preset` in `dpdjax.config.PRESETS` names one
# of each; the paper's scenario is `paper`. The registry, and the preset trained here:

# %%
for p in PRESETS.values():
    e = p.config.env
    print(f"  {p.name:13s} L = {e.n_stations}, t_max = {e.t_max:3d}, {e.n_actions:2d} actions, "
          f"{p.config.n_envs:3d} envs x {p.config.n_updates:3d} updates: {p.description}")
preset = PRESETS[PRESET]
config, env = preset.config, preset.config.env
print(f"\npreset {PRESET!r}: L = {env.n_stations} stations (central: {env.central}), t_max = {env.t_max}, "
      f"{env.n_actions} actions = stay + {env.n_directions} directions x moves of {env.distances} m; "
      f"starts within {env.start_band:.0f} m of a random edge")
print(f"{config.n_envs} episodes per update x {config.n_updates} updates = "
      f"{config.n_envs * config.n_updates * env.t_max:,} env steps; "
      f"{config.n_epochs} epochs x {config.n_minibatches} minibatches; hidden {config.hidden}, "
      f"message size {config.message_dim}, advantage {config.advantage!r}, shaping {config.shaping}")
print(f"hparams: lr {preset.hparams.lr}, gamma {preset.hparams.gamma}, entropy {preset.hparams.ent_coef}, "
      f"IB lambda {preset.hparams.ib_lambda}, beta {preset.hparams.ib_beta}")

# %% [markdown]
# ## 2. Train
#
# Each update rolls out `n_envs` episodes in parallel (one `lax.scan` over the $t_{max}$
# steps, vmapped over episodes), then takes gradient steps on the actor loss (policy
# gradient with the counterfactual advantage of eqs. 24–26), the VDN TD loss
# ($Q_{tot} = \sum_i Q_i$, eqs. 19–20) and the central station's information-bottleneck
# message loss (eqs. 21–23). Updates run in jitted chunks with an orbax checkpoint after
# each; `run` finally evaluates the greedy policy and writes `summary.json`.

# %%
t0 = time.perf_counter()
summary = run(Args(out=out, preset=PRESET, progress=False))
print(f"trained and evaluated in {time.perf_counter() - t0:.0f} s "
      f"({summary['env_steps']:,} env steps, training {summary['wall_time_s']:.0f} s)")
for name in ("initial_bound_m", "random_bound_m", "final_bound_m", "final_stations_in_low_snr",
             "final_min_separation_m", "final_clumped_fraction"):
    print(f"  {name:26s} {summary[name]:.3f}")
print("files:", sorted(os.listdir(out)))

# %% [markdown]
# ## 3. Load the run and roll out the policy
#
# `load_run(directory)` rebuilds the `TrainConfig` from `config.json`, restores the newest
# readable checkpoint and reads the metrics rows (`read_run` returns the same as one `Run`
# record). `evaluate(config, params)` rolls out the greedy policy and the uniform random
# policy on `eval_episodes` fixed starts (the same starts and noise for both). Trajectories
# are time-major: `traj.stations` is [T, N, L, 2] m after each step, `traj.bounds` [T, N] m,
# `traj.in_low_snr` [T, N, L]. `summarize` turns them into the fields of `summary.json`, so
# this rollout reproduces the run's own evaluation.

# %%
config, runner, meta = load_run(out)
print(f"loaded step {meta['step']} (seed {meta['seed']}, messages {'on' if meta['comm'] else 'off'}), "
      f"{len(meta['metrics'])} metrics rows")
params = jax.device_get(runner.params)  # host copies (restored arrays are committed to a device, and
traj, rand = jax.device_get(evaluate(config, params))  # would make evaluate compile again what run() compiled)
T, N, L, _ = traj.stations.shape
print(f"greedy rollout: stations {traj.stations.shape}, bounds {traj.bounds.shape}")
start_bounds = np.asarray(traj.prev_bounds[0])  # before the first move
again = summarize(traj, rand)
print(f"mean bound: start {start_bounds.mean():.2f} m, after {T} steps greedy "
      f"{float(traj.bounds[-1].mean()):.2f} m, random {float(rand.bounds[-1].mean()):.2f} m")
print(f"summarize(...) == summary.json: final bound {again['final_bound_m']:.3f} vs {summary['final_bound_m']:.3f} m")

# %% [markdown]
# A reference for the final bound: the oracle geometry from gradient descent through the
# bound on the true world (notebook 02), which knows the noise field the agents do not see.

# %%
world = World.default()
n_starts, n_steps = (8, 100) if SMALL else (64, 400)
oracle = optimize_geometry(world, jax.random.PRNGKey(0), n_stations=L, n_starts=n_starts, steps=n_steps)
print(f"oracle bound: {float(oracle.bound):.3f} m; greedy policy's mean final bound is "
      f"{float(traj.bounds[-1].mean()) / float(oracle.bound):.2f} x that")

# %% [markdown]
# ## 4. Trajectories on the map
#
# Four evaluation episodes: the greedy policy (blue, markers at the final positions) and the
# random policy from the same starts (orange), with the oracle geometry (squares). Stations
# start within `start_band` of a random edge (section 1) and cannot stop inside the
# forbidden disc; `traj.stations` holds the positions after each step, so each line begins
# one move after the start.

# %%
episodes = [0, 1, 2, 3]
fig, axes = plt.subplots(2, 2, figsize=(10, 9))
for ax, n in zip(axes.ravel(), episodes):
    plot_map(ax, world, trajectories={"trained (greedy)": np.asarray(traj.stations[:, n]),
                                      "random": np.asarray(rand.stations[:, n])},
             geometries={"oracle": np.asarray(oracle.stations)},
             title=f"episode {n}: {float(traj.bounds[-1, n]):.2f} m vs random {float(rand.bounds[-1, n]):.2f} m")
show(fig)

# %% [markdown]
# Where all evaluation episodes end: the final station positions of the greedy policy (dots,
# one colour per station) over the noise field, with the oracle geometry. The bound teaches
# three lessons, and the table below the figure says which ones this policy has learned:
# walk in to the forbidden circle, where path loss is lowest (distance from the emitter);
# spread out around it (episodes ending with two stations closer than `CLUMP_M`); and keep
# out of the low-SNR clusters on the ring (fraction of final stations in them). A short
# training run tends to learn them in that order; the README's results section reports
# what the `paper` preset's longer training reaches.

# %%
fig, ax = plt.subplots(figsize=(6, 5))
plot_map(ax, world, geometries={"oracle": np.asarray(oracle.stations)}, title=f"final positions, {N} episodes")
final = np.asarray(traj.stations[-1]) * KM  # [N, L, 2] km
for l in range(L):
    ax.plot(final[:, l, 0], final[:, l, 1], ".", ms=4, alpha=0.6, color=f"C{l + 2}", label=f"station {l + 1}")
ax.legend(fontsize=7, loc="upper right")
show(fig)


def lessons(stations):  # [..., L, 2] m -> (mean distance to the emitter m, clumped fraction, low-SNR fraction)
    stations = np.asarray(stations)
    dist = np.linalg.norm(stations - np.asarray(world.emitter), axis=-1).mean()
    return dist, (min_separation(stations) < CLUMP_M).mean(), np.asarray(world.in_low_snr(stations)).mean()


print(f"{'':26s} {'distance (m)':>12s} {'clumped':>8s} {'in low SNR':>10s}")
for name, st in [("after the first step", traj.stations[0]), ("greedy, final", traj.stations[-1]),
                 ("random, final", rand.stations[-1]), ("oracle geometry", oracle.stations)]:
    d, c, s = lessons(st)
    print(f"{name:26s} {d:12.0f} {c:8.0%} {s:10.0%}")
print(f"(forbidden radius {world.forbidden_radius:.0f} m, CLUMP_M {CLUMP_M:.0f} m)")

# %% [markdown]
# ## 5. The bound per step
#
# The environment rewards each step with $r_t = -\log_{10}(B_t / 1\,\mathrm m)$ (eq. 27 with the
# CRLB scalarised as $B = \sqrt{\operatorname{tr}\,\mathrm{CRLB}}$ and a log), so the return is the
# negative sum of log-bounds over the episode. Median and interquartile range over the
# evaluation episodes; on the right, the fraction of stations standing in a low-SNR region.

# %%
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

# %% [markdown]
# ## 6. The learning curve
#
# `meta["metrics"]` holds one row per checkpointed chunk, each with per-update lists
# (`dpdjax.runio.metrics_arrays` concatenates them): the mean episode return of the
# training rollouts (the environment's unshaped reward), the mean final bound, the policy
# entropy and the losses. Training samples actions, so its final bound is usually worse than
# the greedy evaluation's; the cell prints both.

# %%
series = metrics_arrays(meta["metrics"])
updates = np.arange(1, len(series["episode_return"]) + 1)
print("per-update metrics:", sorted(series))
print(f"last update's training rollouts: final bound {series['final_bound'][-1]:.2f} m (sampled actions); "
      f"greedy evaluation {float(traj.bounds[-1].mean()):.2f} m")

fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
fig.subplots_adjust(wspace=0.35)
axes[0].plot(updates, series["episode_return"])
axes[0].set(xlabel="update", ylabel="episode return", title="return (eq. 16, unshaped r_t)")
axes[1].plot(updates, series["final_bound"], label="training rollouts (sampled)")
axes[1].axhline(float(traj.bounds[-1].mean()), color="C0", ls="--", lw=0.8, label="greedy evaluation")
axes[1].axhline(float(rand.bounds[-1].mean()), color="C1", ls="--", lw=0.8, label="random policy")
axes[1].axhline(float(oracle.bound), color="k", ls="--", lw=0.8, label="oracle")
axes[1].set(xlabel="update", ylabel="mean final bound (m)", yscale="log", title="final bound")
axes[1].legend(fontsize=7)
axes[2].plot(updates, series["entropy"])
axes[2].set(xlabel="update", ylabel="entropy (nats)", title="policy entropy")
show(fig)

# %% [markdown]
# **Next.** The paper's scenario trains with `python -m dpdjax.train --preset paper --out DIR`
# (add `--no-comm` for the naive agents without messages) and is evaluated again with
# `dpdjax evaluate --run DIR --out EVAL`; `load_run(DIR)` and the cells above read it the
# same way. The README's results section compares it with the oracle and the GA/PSO
# baselines over five seeds.
