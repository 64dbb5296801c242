"""The benchmark suite: dpdjax and a straightforward baseline, measured side by side in one run.

    python -m benchmarks.run [--quick] [--only {crlb,dpd,env,train} ...] [--out benchmarks/results.json]

Groups (each row times dpdjax and its baseline in the same process):

Two kinds of NumPy baseline (the row field ``baseline_kind``, :data:`BASELINE_KINDS`): "textbook",
the straightforward algorithm, and "same algorithm", the algorithm dpdjax runs, written in NumPy
and vectorised over the batch (rows ``*_numpy_same``); "unvectorised" rows compare with dpdjax
itself one episode at a time.

* crlb  — the error bound sqrt(trace CRLB) of random feasible geometries: jitted, vmapped
  ``dpdjax.crlb.error_bound`` (closed form) and, for reference, the jitted eq. 15 path, against
  a NumPy eq. 15 loop with the explicit projector (``benchmarks.numpy_reference``) and against
  the same closed form in NumPy, vectorised over the geometries; ``jax.grad`` of the bound
  w.r.t. the stations against NumPy central differences (4L eq. 15 evaluations per gradient)
  and against central differences of the vectorised NumPy closed form.
* dpd   — ``dpdjax.estimator.estimate`` over the whole map, vmapped over noise realisations,
  against a NumPy brute-force grid (direct eq. 14 sum) plus scipy Nelder-Mead and against the
  same FFT delay table + trust-region Newton estimator in NumPy, at equal accuracy (RMSEs
  reported); eq. 14 cost evaluations per second and their FLOP rate as a fraction of a
  measured f32 matmul.
* env   — random-policy env-steps/s of the vmapped environment (``dpdjax.env.random_rollout``,
  as in ``benchmarks.env_throughput``) against the same environment
  stepped one episode at a time from a Python loop (a jitted single-episode step); one vmapped
  ``env.step`` against the same step in NumPy, vectorised over the episodes.
* train — env-steps/s of the paper preset's update (rollout + VDN/IB update) against the same
  update with one episode per update (no vectorisation); compile time; scaling tables.

Where the time goes inside one environment step and one update: ``python -m benchmarks.breakdown``.

The NumPy baselines run with OPENBLAS_NUM_THREADS=1 unless set: on a small shared machine,
multithreaded OpenBLAS is 10-25x slower on these small matrices (e.g. the 384 x 3 by 3 x 384
product of the projector), so one thread is the baseline's fastest configuration.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported (see the docstring)

import argparse
import dataclasses
import datetime
import functools
import math
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, List

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
import scipy

from benchmarks import numpy_reference as ref
from benchmarks.env_throughput import rollout_program
from dpdjax.cliutil import OneLineParser, run_command
from dpdjax.config import PRESETS, HParams, TrainConfig
from dpdjax.crlb import crlb, error_bound, error_bounds
from dpdjax.env import EnvConfig, EnvState, LocationEnv
from dpdjax.estimator import DEFAULT_N_REFINE, DEFAULT_RESOLUTION, dpd_cost, estimate, grid_points
from dpdjax.physics import World, sample_statistic, synthesize
from dpdjax.runio import atomic_write_json
from dpdjax.timing import best_of, interleaved_best
from dpdjax.train import init_runner, make_chunk, make_components

GROUPS = ("crlb", "dpd", "env", "train")
DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json")


# ---------------------------------------------------------------------------------------
# SIZES
# ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Sizes:
    """Problem sizes of one run (full or --quick)."""

    crlb_geometries: int = 4096
    crlb_numpy: int = 64  # geometries timed through the NumPy eq. 15 loop
    crlb_eq15_jax: int = 1024  # geometries through the jitted eq. 15 path (O((JLM)^2) memory each)
    grad_numpy: int = 16
    dpd_realisations: int = 256
    dpd_numpy: int = 8
    dpd_numpy_same: int = 32  # realisations through the NumPy FFT + Newton estimator (vectorised)
    dpd_map_batch: int = 8  # also time estimate under lax.map with this batch size (0: skip; --quick)
    dpd_cost_realisations: int = 8
    env_n_envs: tuple = (1024, 4096)
    env_steps: int = 100
    env_repeats: int = 2
    env_loop_steps: int = 300  # steps of the one-episode-at-a-time baseline
    env_step_n_envs: int = 1024  # episodes of the single-step row against the batched NumPy step
    env_step_fast: bool = True  # also time the step with EnvConfig().fast() (not in --quick)
    train_preset: str = "paper"
    train_baseline_updates: int = 10  # updates per chunk at n_envs = 1
    scaling_t_max: int = 25
    scaling_envs: tuple = (256, 1024, 4096, 8192)
    scaling_stations: tuple = (3, 5, 8)
    scaling_stations_n_envs: int = 1024
    matmul_n: int = 2048  # the f32 matmul that sets the machine's FLOP rate
    repeats: int = 3
    concurrent_compile: bool = False  # compile independent programs two at a time (--quick)


FULL = Sizes()
QUICK = Sizes(crlb_geometries=256, crlb_numpy=4, crlb_eq15_jax=16, grad_numpy=2, dpd_realisations=8, dpd_numpy=2, dpd_numpy_same=4, dpd_map_batch=0,
              dpd_cost_realisations=2, env_n_envs=(64,), env_steps=10, env_repeats=1, env_loop_steps=20,
              env_step_n_envs=64, env_step_fast=False,
              train_preset="test", train_baseline_updates=2, scaling_envs=(), scaling_stations=(), matmul_n=1024,
              repeats=2, concurrent_compile=True)

CRLB_L, CRLB_M = 3, 4  # the CRLB rows: L = 3 stations, M = 4 elements (J = 32, K = 8 defaults)
DPD_SNR_DB = 0.0  # per element per bin at 1 km; stations at 3 km: -9.5 dB, +17.6 dB after the JKM gain
DPD_RANGE = 3000.0


def expected_rows(sizes: Sizes, groups=GROUPS) -> List[str]:
    """Names of the rows a run with ``sizes`` writes, in order."""
    names = {
        "crlb": ["crlb_error_bound", "crlb_error_bound_numpy_same", "crlb_eq15_jax", "crlb_gradient",
                 "crlb_gradient_numpy_same", "crlb_error_bounds", "crlb_error_bounds_numpy_same",
                 "crlb_gradient_batched", "crlb_gradient_batched_numpy_same"],
        "dpd": ["dpd_estimate", "dpd_estimate_numpy_same", "dpd_cost"],
        "env": [f"env_steps_{n}" for n in sizes.env_n_envs] + ["env_steps_numpy_same"],
        "train": ["train_paper", "train_compile"],
    }
    return [n for g in groups for n in names[g]]


# ---------------------------------------------------------------------------------------
# TIMING
# ---------------------------------------------------------------------------------------
INTERLEAVED_ROUNDS = 5  # rounds of interleaved_best for the rows whose two sides share the machine's state


def jax_time(fn, *args, repeats: int) -> tuple:
    """(compile-and-first-call seconds, best wall seconds of ``repeats`` calls after a warm-up
    (:func:`dpdjax.timing.best_of`), the first call's output) of a jitted ``fn``."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    return first, best_of(fn, *args, repeats=repeats)[0], out


# What a row's baseline is (the row field ``baseline_kind``):
BASELINE_KINDS = {
    "same algorithm": "the algorithm dpdjax runs, written in NumPy (float64), vectorised over the batch",
    "textbook": "the straightforward algorithm from the design (eq. 15 with the explicit projector, "
                "central differences of it, brute-force direct eq. 14 grid + Nelder-Mead), NumPy float64",
    "unvectorised": "dpdjax's own jitted program, one episode at a time (no batch axis)",
}


def row(name: str, *, group: str, what: str, dpdjax: float, baseline, units: str, baseline_what: str = "",
        baseline_kind: str | None = None, target: str = "", target_kind: str | None = None,
        target_value: float | None = None, extra: Dict | None = None) -> Dict:
    """One result row. target_kind: "ratio" (dpdjax / baseline >= value), "absolute" (dpdjax >= value), None.
    baseline_kind: a key of :data:`BASELINE_KINDS`, or None for a row without a baseline."""
    if baseline_kind is not None and baseline_kind not in BASELINE_KINDS:
        raise ValueError(f"baseline_kind: must be one of {tuple(BASELINE_KINDS)}, got {baseline_kind!r}")
    ratio = dpdjax / baseline if baseline else None
    if target_kind == "ratio":
        met = ratio is not None and ratio >= target_value
    elif target_kind == "absolute":
        met = dpdjax >= target_value
    else:
        met = None
    return dict(name=name, group=group, what=what, dpdjax=float(dpdjax),
                baseline=None if baseline is None else float(baseline), baseline_what=baseline_what,
                baseline_kind=baseline_kind,
                ratio=None if ratio is None else float(ratio), units=units, target=target,
                target_kind=target_kind, target_value=target_value, met=met, extra=extra or {})


def log(msg: str) -> None:
    print(msg, flush=True)


# ---------------------------------------------------------------------------------------
# CRLB
# ---------------------------------------------------------------------------------------
def random_feasible_stations(seed: int, n: int, n_stations: int, world: World) -> np.ndarray:
    """Uniform station positions on the map, outside the forbidden disc.  [n, L, 2] m."""
    rng = np.random.default_rng(seed)
    h, r0, em = world.half_extent, world.forbidden_radius, np.asarray(world.emitter)
    pts = np.empty((0, 2))
    while pts.shape[0] < n * n_stations:
        cand = rng.uniform(-h, h, size=(2 * n * n_stations, 2))
        pts = np.concatenate([pts, cand[np.linalg.norm(cand - em, axis=1) >= r0]])
    return pts[:n * n_stations].reshape(n, n_stations, 2)


def bench_crlb(sizes: Sizes) -> Dict:
    world = World.create(n_elements=CRLB_M)
    nworld = ref.from_world(world)
    st_np = random_feasible_stations(0, sizes.crlb_geometries, CRLB_L, world)
    st = jnp.asarray(st_np, jnp.float32)
    bound_of = lambda s, w: error_bound(w.scenario(s))

    log(f"crlb: error_bound, {sizes.crlb_geometries} geometries (L={CRLB_L}, M={CRLB_M}, J=32, K=8)")
    bound_fn = jax.jit(jax.vmap(bound_of, in_axes=(0, None)))
    compile_s, t_jax, b_jax = jax_time(bound_fn, st, world, repeats=max(5, sizes.repeats))
    n_np = sizes.crlb_numpy
    b_np = np.empty(n_np)
    t0 = time.perf_counter()
    for i in range(n_np):
        b_np[i] = ref.bound_of_stations(nworld, st_np[i])
    t_np = (time.perf_counter() - t0) / n_np
    err = float(np.max(np.abs(np.asarray(b_jax[:n_np]) - b_np) / b_np))
    rows = [row("crlb_error_bound", group="crlb", what="dpdjax.crlb.error_bound (closed form), jit+vmap, f32",
                dpdjax=sizes.crlb_geometries / t_jax, baseline=1.0 / t_np, units="geometries/s",
                baseline_what=f"NumPy eq. 15 loop, explicit P_perp, f64 ({n_np} geometries)",
                baseline_kind="textbook", target=">= 1000x", target_kind="ratio", target_value=1000.0,
                extra=dict(geometries=sizes.crlb_geometries, compile_s=compile_s, seconds=t_jax,
                           numpy_s_per_geometry=t_np, max_rel_diff_vs_numpy=err))]

    log(f"crlb: the same closed form in NumPy, vectorised over the {sizes.crlb_geometries} geometries")
    t_same, cpu_same = best_of(ref.error_bounds_closed_form, nworld, st_np, repeats=max(5, sizes.repeats))
    b_same = ref.error_bounds_closed_form(nworld, st_np)
    err_same = float(np.max(np.abs(np.asarray(b_jax) - b_same) / b_same))
    rows.append(row("crlb_error_bound_numpy_same", group="crlb",
                    what="dpdjax.crlb.error_bound (closed form), jit+vmap, f32 (the crlb_error_bound figure)",
                    dpdjax=sizes.crlb_geometries / t_jax, baseline=sizes.crlb_geometries / t_same,
                    units="geometries/s",
                    baseline_what=f"NumPy closed form (world fields + waveform sums + O(L) Fisher), one vectorised "
                                  f"call over the {sizes.crlb_geometries} geometries, f64",
                    baseline_kind="same algorithm", target=">= 5x", target_kind="ratio", target_value=5.0,
                    extra=dict(geometries=sizes.crlb_geometries, seconds=t_jax, numpy_seconds=t_same,
                               numpy_cpu_seconds=cpu_same, max_rel_diff_vs_numpy=err_same)))

    n_eq = sizes.crlb_eq15_jax
    log(f"crlb: eq. 15 in JAX, {n_eq} geometries")

    def eq15_bounds(s, w):
        c = jax.lax.map(lambda x: crlb(w.scenario(x)), s, batch_size=min(64, s.shape[0]))
        return jnp.sqrt(c[:, 0, 0] + c[:, 1, 1])

    eq15_fn = jax.jit(eq15_bounds)
    compile_eq, t_eq, b_eq = jax_time(eq15_fn, st[:n_eq], world, repeats=sizes.repeats)
    err_eq = float(np.nanmax(np.abs(np.asarray(b_eq[:n_np]) - b_np) / b_np))
    rows.append(row("crlb_eq15_jax", group="crlb",
                    what="dpdjax.crlb.crlb (eq. 15, explicit projector), jit+lax.map, f32",
                    dpdjax=n_eq / t_eq, baseline=1.0 / t_np, units="geometries/s",
                    baseline_what="NumPy eq. 15 loop (same as above)", baseline_kind="same algorithm",
                    target="(reference path, no target)",
                    extra=dict(geometries=n_eq, compile_s=compile_eq, seconds=t_eq, max_rel_diff_vs_numpy=err_eq)))

    log(f"crlb: gradient w.r.t. stations, {sizes.crlb_geometries} geometries")
    grad_fn = jax.jit(jax.vmap(jax.grad(bound_of), in_axes=(0, None)))
    compile_g, t_g, g_jax = jax_time(grad_fn, st, world, repeats=max(5, sizes.repeats))
    n_g = sizes.grad_numpy
    g_np = np.empty((n_g, CRLB_L, 2))
    t0 = time.perf_counter()
    for i in range(n_g):
        g_np[i] = ref.bound_gradient_fd(nworld, st_np[i])
    t_gnp = (time.perf_counter() - t0) / n_g
    g_err = float(np.max(np.linalg.norm((np.asarray(g_jax[:n_g]) - g_np).reshape(n_g, -1), axis=1)
                         / np.linalg.norm(g_np.reshape(n_g, -1), axis=1)))
    rows.append(row("crlb_gradient", group="crlb", what="jax.grad of error_bound w.r.t. stations, jit+vmap, f32",
                    dpdjax=sizes.crlb_geometries / t_g, baseline=1.0 / t_gnp, units="gradients/s",
                    baseline_what=f"NumPy central differences, {4 * CRLB_L} eq. 15 calls each, f64 ({n_g} geometries)",
                    baseline_kind="textbook", target="(report ratio)",
                    extra=dict(compile_s=compile_g, seconds=t_g, numpy_s_per_gradient=t_gnp,
                               max_rel_diff_vs_numpy=g_err)))

    log(f"crlb: gradients by central differences of the NumPy closed form, {sizes.crlb_geometries} geometries")
    t_gs, cpu_gs = best_of(ref.error_bound_gradients, nworld, st_np, repeats=max(3, sizes.repeats))
    g_same = ref.error_bound_gradients(nworld, st_np)
    n_all = sizes.crlb_geometries
    gs_err = float(np.max(np.linalg.norm((np.asarray(g_jax) - g_same).reshape(n_all, -1), axis=1)
                          / np.linalg.norm(g_same.reshape(n_all, -1), axis=1)))
    rows.append(row("crlb_gradient_numpy_same", group="crlb",
                    what="jax.grad of error_bound w.r.t. stations, jit+vmap, f32 (the crlb_gradient figure)",
                    dpdjax=n_all / t_g, baseline=n_all / t_gs, units="gradients/s",
                    baseline_what=f"NumPy central differences (1 cm) of the closed form: all {4 * CRLB_L} perturbed "
                                  f"geometries of all {n_all} in one vectorised call, f64",
                    baseline_kind="same algorithm", target="(report ratio)",
                    extra=dict(geometries=n_all, seconds=t_g, numpy_seconds=t_gs, numpy_cpu_seconds=cpu_gs,
                               bounds_per_gradient=4 * CRLB_L, max_rel_diff_vs_numpy=gs_err)))
    rows += bench_crlb_batched(sizes, world, nworld, st, st_np, b_np, t_np)
    return dict(rows=rows)


def bench_crlb_batched(sizes: Sizes, world, nworld, st, st_np, b_np, t_np) -> List[Dict]:
    """The rows of ``dpdjax.crlb.error_bounds`` (one batch, the sums written out)
    and its gradient, against the textbook eq. 15 loop (``b_np``, ``t_np`` of :func:`bench_crlb`)
    and against the same algorithm written well in NumPy (``numpy_reference.error_bounds_direct``,
    float64; its float32 time is recorded too)."""
    G, n_np = sizes.crlb_geometries, sizes.crlb_numpy
    log(f"crlb: error_bounds (one batch), {G} geometries")
    compile_s, t_b, b_b = jax_time(error_bounds, world, st, repeats=max(20, sizes.repeats))
    log("crlb: the same batch in NumPy (error_bounds_direct), f64 and f32, rounds interleaved with error_bounds")
    reps = max(20, sizes.repeats)
    best = interleaved_best({"jax": (error_bounds, (world, st)), "f64": (ref.error_bounds_direct, (nworld, st_np)),
                             "f32": (ref.error_bounds_direct, (nworld, st_np, np.float32))},
                            rounds=INTERLEAVED_ROUNDS, repeats=reps)
    t_b, (t_same, cpu_same), (t_same32, _) = min(t_b, best["jax"][0]), best["f64"], best["f32"]
    err = float(np.max(np.abs(np.asarray(b_b[:n_np]) - b_np) / b_np))
    rows = [row("crlb_error_bounds", group="crlb",
                what="dpdjax.crlb.error_bounds (closed form, one batch, the sums over stations and regions written out), f32",
                dpdjax=G / t_b, baseline=1.0 / t_np, units="geometries/s",
                baseline_what=f"NumPy eq. 15 loop, explicit P_perp, f64 ({n_np} geometries)",
                baseline_kind="textbook", target="(report ratio)",
                extra=dict(geometries=G, compile_s=compile_s, seconds=t_b, max_rel_diff_vs_numpy=err))]
    b_same = ref.error_bounds_direct(nworld, st_np)
    err_same = float(np.max(np.abs(np.asarray(b_b) - b_same) / b_same))
    rows.append(row("crlb_error_bounds_numpy_same", group="crlb",
                    what="dpdjax.crlb.error_bounds, f32 (the crlb_error_bounds figure)",
                    dpdjax=G / t_b, baseline=G / t_same, units="geometries/s",
                    baseline_what=f"NumPy error_bounds_direct (the same arithmetic, [L, G] arrays, in-place), one call "
                                  f"over the {G} geometries, f64; timed in {INTERLEAVED_ROUNDS} rounds interleaved "
                                  f"with error_bounds",
                    baseline_kind="same algorithm", target=">= 5x", target_kind="ratio", target_value=5.0,
                    extra=dict(geometries=G, seconds=t_b, numpy_seconds=t_same, numpy_cpu_seconds=cpu_same,
                               numpy_f32_seconds=t_same32, ratio_vs_numpy_f32=t_same32 / t_b,
                               max_rel_diff_vs_numpy=err_same)))

    log(f"crlb: gradient of error_bounds, {G} geometries")
    gfn = jax.jit(jax.grad(lambda w, s: jnp.sum(error_bounds(w, s)), argnums=1))
    compile_g, t_g, g_b = jax_time(gfn, world, st, repeats=max(20, sizes.repeats))
    direct_grads = functools.partial(ref.error_bound_gradients, bounds=ref.error_bounds_direct)
    t_gs, cpu_gs = best_of(direct_grads, nworld, st_np, repeats=max(5, sizes.repeats))
    g_same = direct_grads(nworld, st_np)
    g_err = float(np.max(np.linalg.norm((np.asarray(g_b) - g_same).reshape(G, -1), axis=1)
                         / np.linalg.norm(g_same.reshape(G, -1), axis=1)))
    rows.append(row("crlb_gradient_batched", group="crlb",
                    what="jax.grad of sum(error_bounds) w.r.t. the stations (every geometry's gradient), jit, f32",
                    dpdjax=G / t_g, baseline=1.0 / t_np / (4 * CRLB_L), units="gradients/s",
                    baseline_what=f"NumPy central differences, {4 * CRLB_L} eq. 15 calls each, f64 "
                                  f"(from the eq. 15 loop's time per geometry)",
                    baseline_kind="textbook", target="(report ratio)",
                    extra=dict(compile_s=compile_g, seconds=t_g, max_rel_diff_vs_numpy=g_err)))
    rows.append(row("crlb_gradient_batched_numpy_same", group="crlb",
                    what="jax.grad of sum(error_bounds), jit, f32 (the crlb_gradient_batched figure)",
                    dpdjax=G / t_g, baseline=G / t_gs, units="gradients/s",
                    baseline_what=f"NumPy central differences (1 cm) of error_bounds_direct: all {4 * CRLB_L} "
                                  f"perturbed geometries of all {G} in one call, f64",
                    baseline_kind="same algorithm", target="(report ratio)",
                    extra=dict(geometries=G, seconds=t_g, numpy_seconds=t_gs, numpy_cpu_seconds=cpu_gs,
                               bounds_per_gradient=4 * CRLB_L, max_rel_diff_vs_numpy=g_err)))
    return rows


# ---------------------------------------------------------------------------------------
# DPD
# ---------------------------------------------------------------------------------------
def flops_per_cost_eval(n_bins: int, n_elements: int) -> int:
    """FLOP count model of one eq. 14 evaluation (one point, one station), direct sum.

    Real additions and multiplications count 1, and so does each sqrt, sin and cos (a lower
    bound on the work): range 6, direction cosine 4, steering M (cos, sin, 2 mul) = 4M, delay
    phases J (mul, cos, sin) = 3J plus 1, the contraction sum_m conj(a_m) y_jm, J M complex
    multiply-adds = 8JM, the beam sum_j phase_j t_j = 8J, |beam|^2 and the sum over stations 4.
    """
    J, M = n_bins, n_elements
    return 8 * J * M + 11 * J + 4 * M + 15


def matmul_flops(n: int = 2048, repeats: int = 5) -> float:
    """Measured FLOP/s of a jitted f32 n x n matmul (2 n^3 FLOP)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    f = jax.jit(jnp.matmul)
    _, t, _ = jax_time(f, a, b, repeats=repeats)
    return 2.0 * n ** 3 / t


def elementwise_ns(fn, n: int = 1 << 20, repeats: int = 5) -> float:
    """Wall nanoseconds per element of a jitted f32 elementwise ``fn`` on n values in [-pi, pi]."""
    x = jax.random.uniform(jax.random.PRNGKey(2), (n,), jnp.float32, -jnp.pi, jnp.pi)
    _, t, _ = jax_time(jax.jit(fn), x, repeats=repeats)
    return 1e9 * t / n


def dpd_geometry():
    world = World.free_space(snr_db=DPD_SNR_DB)
    ang = np.deg2rad([90.0, 210.0, 330.0])
    stations = jnp.asarray(DPD_RANGE * np.stack([np.cos(ang), np.sin(ang)], -1), jnp.float32)
    return world, world.scenario(stations)


def bench_dpd(sizes: Sizes) -> Dict:
    world, sc = dpd_geometry()
    h = world.half_extent
    bounds = ((-h, h), (-h, h))
    n = sizes.dpd_realisations
    z = jax.jit(jax.vmap(synthesize, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(1), n), sc)
    z_np = np.asarray(z, np.complex128)
    nsc = ref.from_scenario(sc)
    emitter = np.asarray(sc.emitter)
    pts, (nx, ny) = grid_points(bounds, DEFAULT_RESOLUTION)
    G, L, J, M = pts.shape[0], sc.n_stations, sc.n_bins, sc.n_elements
    bound = float(error_bound(sc))

    log(f"dpd: estimate over the map ({nx} x {ny} grid, {DEFAULT_RESOLUTION:g} m), {n} realisations vmapped")
    est_fn = jax.jit(jax.vmap(lambda zz, s: estimate(zz, s, bounds=bounds), in_axes=(0, None)))
    compile_s, t_jax, p_jax = jax_time(est_fn, z, sc, repeats=sizes.repeats)
    p_jax = np.asarray(p_jax, np.float64)
    n_np = sizes.dpd_numpy
    p_np = np.empty((n_np, 2))
    t0 = time.perf_counter()
    for i in range(n_np):
        p_np[i] = ref.estimate(z_np[i], nsc, bounds=bounds, resolution=DEFAULT_RESOLUTION)
    t_np = (time.perf_counter() - t0) / n_np
    rmse = lambda p: float(np.sqrt(np.mean(np.sum((p - emitter) ** 2, -1))))
    extra = dict(realisations=n, numpy_realisations=n_np, grid_points=G, compile_s=compile_s, seconds=t_jax,
                 numpy_s_per_estimate=t_np, error_bound_m=bound, rmse_dpdjax_m=rmse(p_jax),
                 rmse_dpdjax_same_subset_m=rmse(p_jax[:n_np]), rmse_numpy_m=rmse(p_np),
                 max_estimate_diff_same_subset_m=float(np.max(np.linalg.norm(p_jax[:n_np] - p_np, axis=-1))),
                 snr_db_per_element_per_bin_at_stations=DPD_SNR_DB - 20 * math.log10(DPD_RANGE / 1000.0))
    rows = [row("dpd_estimate", group="dpd",
                what="dpdjax.estimator.estimate (FFT grid + Newton), whole map, jit+vmap, f32",
                dpdjax=n / t_jax, baseline=1.0 / t_np, units="estimates/s",
                baseline_what=f"NumPy grid (direct eq. 14) + scipy Nelder-Mead, f64 ({n_np} realisations)",
                baseline_kind="textbook", target=">= 50x at equal accuracy", target_kind="ratio", target_value=50.0,
                extra=extra)]

    n_same = sizes.dpd_numpy_same
    log(f"dpd: the same estimator in NumPy (FFT table + Newton), {n_same} realisations vectorised")
    t_same, cpu_same = best_of(lambda: ref.estimate_fft_newton(z_np[:n_same], nsc, bounds=bounds,
                                                               resolution=DEFAULT_RESOLUTION),
                               repeats=max(1, sizes.repeats - 1))
    p_same = ref.estimate_fft_newton(z_np[:n_same], nsc, bounds=bounds, resolution=DEFAULT_RESOLUTION)
    mapped = {}
    if sizes.dpd_map_batch:  # the same estimates, vmapped over batches of dpd_map_batch realisations
        bs = sizes.dpd_map_batch
        log(f"dpd: estimate under lax.map, batches of {bs} realisations")
        map_fn = jax.jit(lambda zz, s: jax.lax.map(lambda x: estimate(x, s, bounds=bounds), zz, batch_size=bs))
        _, t_map, p_map = jax_time(map_fn, z, sc, repeats=sizes.repeats)
        mapped = dict(dpdjax_lax_map_batch=bs, dpdjax_lax_map_estimates_per_s=n / t_map,
                      dpdjax_lax_map_ratio=(n / t_map) / (n_same / t_same),
                      dpdjax_lax_map_max_diff_from_vmap_m=float(np.max(np.linalg.norm(
                          np.asarray(p_map, np.float64) - p_jax, axis=-1))))
    rows.append(row("dpd_estimate_numpy_same", group="dpd",
                    what="dpdjax.estimator.estimate (FFT grid + Newton), whole map, jit+vmap, f32 "
                         "(the dpd_estimate figure)",
                    dpdjax=n / t_jax, baseline=n_same / t_same, units="estimates/s",
                    baseline_what=f"NumPy FFT delay table (oversample 16, linear interpolation) over the same grid + "
                                  f"{DEFAULT_N_REFINE} trust-region Newton steps (closed-form derivatives), "
                                  f"{n_same} realisations vectorised, f64",
                    baseline_kind="same algorithm", target=">= 5x at equal accuracy", target_kind="ratio",
                    target_value=5.0,
                    extra=dict(realisations=n, numpy_realisations=n_same, seconds=t_jax, numpy_seconds=t_same,
                               numpy_cpu_seconds=cpu_same, rmse_dpdjax_same_subset_m=rmse(p_jax[:n_same]),
                               rmse_numpy_m=rmse(p_same), error_bound_m=bound,
                               max_estimate_diff_same_subset_m=float(
                                   np.max(np.linalg.norm(p_jax[:n_same] - p_same, axis=-1))), **mapped)))

    log("dpd: eq. 14 cost evaluations, and the machine's f32 matmul rate")
    peak = matmul_flops(sizes.matmul_n)
    nc = sizes.dpd_cost_realisations
    cost_fn = jax.jit(jax.vmap(dpd_cost, in_axes=(0, None, None)))
    _, t_cost, c_jax = jax_time(cost_fn, z[:nc], sc, pts, repeats=sizes.repeats)
    pts_np = np.asarray(pts, np.float64)
    c_np = ref.dpd_cost(z_np[0], nsc, pts_np)
    t_cost_np = best_of(ref.dpd_cost, z_np[0], nsc, pts_np, repeats=max(1, sizes.repeats - 1))[0]
    c_err = float(np.max(np.abs(np.asarray(c_jax[0]) - c_np)) / np.max(np.abs(c_np)))
    evals_jax = nc * G * L / t_cost
    flop = flops_per_cost_eval(J, M)
    rows.append(row("dpd_cost", group="dpd", what="dpdjax.estimator.dpd_cost (direct eq. 14), jit+vmap, f32",
                    dpdjax=evals_jax, baseline=G * L / t_cost_np, units="(point x station) evals/s",
                    baseline_what="NumPy direct eq. 14 sum, f64", baseline_kind="same algorithm",
                    target="(report FLOP fraction)",
                    extra=dict(flops_per_eval=flop, flop_model="8JM + 11J + 4M + 15 per (point, station)",
                               gflops=evals_jax * flop / 1e9, matmul_gflops=peak / 1e9,
                               fraction_of_matmul=evals_jax * flop / peak, max_rel_diff_vs_numpy=c_err,
                               # what bounds it: sin/cos are far slower than mul or exp in XLA CPU f32
                               ns_per_element=dict(sin_cos=elementwise_ns(lambda x: jnp.sin(x) + jnp.cos(x)),
                                                   exp=elementwise_ns(jnp.exp),
                                                   mul_add=elementwise_ns(lambda x: 1.5 * x + 2.0)))))
    return dict(rows=rows, machine=dict(matmul_f32_gflops=peak / 1e9))


# ---------------------------------------------------------------------------------------
# COMPILATION
# ---------------------------------------------------------------------------------------
def compile_all(lowered: Dict[str, object], *, concurrent: bool) -> Dict[str, tuple]:
    """Compile lowered JAX programs: {name: (compiled, seconds)}.

    With ``concurrent`` two compile at a time (XLA releases the GIL while compiling), which
    nearly halves the wall time of a compile-bound run on two cores; each one's seconds are
    then inflated by the other's, so reported compile times come from sequential compiles.
    """
    def one(item):
        name, low = item
        t0 = time.perf_counter()
        compiled = low.compile()
        return name, (compiled, time.perf_counter() - t0)

    if concurrent and len(lowered) > 1:
        with ThreadPoolExecutor(max_workers=2) as pool:
            return dict(pool.map(one, lowered.items()))
    return dict(map(one, lowered.items()))


# ---------------------------------------------------------------------------------------
# ENVIRONMENT
# ---------------------------------------------------------------------------------------
def env_loop_programs(t_max: int) -> Dict[str, object]:
    """The gym-style baseline's two programs: a jitted single-episode step and reset, lowered."""
    env = LocationEnv(EnvConfig(t_max=t_max))
    params = env.default_params()

    def step(key, state, actions, params):
        key, k = jax.random.split(key)
        obs, state, r, done, _ = env.step(k, state, actions, params)
        return key, obs, state, r, done

    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(env.reset, key, params)[1]
    actions = jax.ShapeDtypeStruct((env.config.n_stations,), jnp.int32)
    return dict(loop_step=jax.jit(step).lower(key, state, actions, params),
                loop_reset=jax.jit(env.reset).lower(key, params))


def env_python_loop(step, reset, n_steps: int, t_max: int) -> Dict:
    """The gym-style baseline: one episode at a time, the jitted single-episode step called from Python.

    Each step draws actions on the host, calls the step and reads the observation, reward and
    done flag back (what a host-side policy needs); episodes reset when done.
    """
    env = LocationEnv(EnvConfig(t_max=t_max))
    params = env.default_params()
    L, A = env.config.n_stations, env.config.n_actions
    rng = np.random.default_rng(0)

    def run(n, key):
        obs, state = reset(key, params)
        for _ in range(n):
            key, obs, state, r, done = step(key, state, rng.integers(0, A, L).astype(np.int32), params)
            np.asarray(obs.agents), np.asarray(obs.central), float(r)
            if bool(done):
                key, k = jax.random.split(key)
                obs, state = reset(k, params)
        return key

    t0 = time.perf_counter()
    key = run(t_max + 1, jax.random.PRNGKey(0))  # warm-up through one episode end
    warmup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(n_steps, key)
    dt = time.perf_counter() - t0
    return dict(env_steps_per_s=n_steps / dt, seconds=dt, warmup_s=warmup_s)


def env_step_inputs(env: LocationEnv, n_envs: int, seed: int = 0):
    """E = n_envs episodes mid-way (t = t_max / 2): feasible random stations, estimates within ~100 m
    of the emitter, random actions, per-episode keys. -> (keys, EnvState, actions [E, L] int32, NumPy twins)."""
    world = env.default_params().world
    L = env.config.n_stations
    rng = np.random.default_rng(seed)
    stations = random_feasible_stations(seed, n_envs, L, world)
    estimate = np.asarray(world.emitter) + rng.normal(0.0, 100.0, (n_envs, 2))
    actions = rng.integers(0, env.config.n_actions, (n_envs, L)).astype(np.int32)
    t = np.full(n_envs, env.config.t_max // 2, np.int32)
    state = EnvState(stations=jnp.asarray(stations, jnp.float32), estimate=jnp.asarray(estimate, jnp.float32),
                     t=jnp.asarray(t), bound=jnp.zeros(n_envs, jnp.float32))
    np_state = ref.NpEnvState(stations=stations, estimate=estimate, t=t.astype(np.int64), bound=np.zeros(n_envs))
    return jax.random.split(jax.random.PRNGKey(seed + 1), n_envs), state, jnp.asarray(actions), actions, np_state


def env_step_programs(n_envs: int, t_max: int, fast: bool = False) -> Dict[str, object]:
    """One ``env.step`` vmapped over ``n_envs`` episodes, and the statistics it draws, lowered
    (with ``fast``, also the step of ``EnvConfig(t_max).fast()``)."""
    env = LocationEnv(EnvConfig(t_max=t_max))
    params = env.default_params()
    keys, state, actions, _, _ = env_step_inputs(env, n_envs)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    fast_step = {}
    if fast:
        env_fast = LocationEnv(EnvConfig(t_max=t_max).fast())
        fast_step = dict(step_fast=jax.jit(jax.vmap(env_fast.step, in_axes=(0, 0, 0, None))).lower(
            keys, state, actions, params))

    def statistic(keys, state, actions, params):  # what env.step's sense draws from the same keys
        w = params.world
        return jax.vmap(lambda k, s, a: sample_statistic(k, w.scenario(env.move(s, a, w))))(keys, state.stations,
                                                                                             actions)

    return dict(step=step.lower(keys, state, actions, params),
                step_statistic=jax.jit(statistic).lower(keys, state, actions, params), **fast_step)


def bench_env_step_numpy(sizes: Sizes, step, statistic, step_fast=None) -> Dict:
    """The row env_steps_numpy_same: one vmapped env.step against ref.env_step_batched, same episodes."""
    n, t_max = sizes.env_step_n_envs, sizes.env_steps
    env = LocationEnv(EnvConfig(t_max=t_max))
    params = env.default_params()
    world = params.world
    nworld = ref.from_world(world)
    keys, state, actions, actions_np, np_state = env_step_inputs(env, n)
    reps = max(5, sizes.repeats)
    t_jax, cpu_jax = best_of(step, keys, state, actions, params, repeats=reps)
    kw = dict(moves=ref.action_displacements(env.config.n_directions, env.config.distances), t_max=t_max,
              bound_cap=env.config.bound_cap, n_track=env.config.n_track)
    rng = np.random.default_rng(0)
    t_np, cpu_np = best_of(lambda: ref.env_step_batched(nworld, np_state, actions_np, rng, **kw), repeats=reps)
    # Agreement: the NumPy step fed the statistics dpdjax's step drew (float32 against float64).
    obs, new, reward, done, _ = step(keys, state, actions, params)
    u, noise_hat = statistic(keys, state, actions, params)
    feats, central, np_new, np_reward, np_done, _ = ref.env_step_batched(
        nworld, np_state, actions_np, statistic=(np.asarray(u), np.asarray(noise_hat)), **kw)
    agree = dict(max_abs_diff_agent_features=float(np.max(np.abs(np.asarray(obs.agents) - feats))),
                 max_abs_diff_central=float(np.max(np.abs(np.asarray(obs.central) - central))),
                 max_station_diff_m=float(np.max(np.abs(np.asarray(new.stations) - np_new.stations))),
                 max_estimate_diff_m=float(np.max(np.linalg.norm(np.asarray(new.estimate) - np_new.estimate, axis=-1))),
                 max_rel_diff_bound=float(np.max(np.abs(np.asarray(new.bound) - np_new.bound) / np_new.bound)),
                 max_abs_diff_reward=float(np.max(np.abs(np.asarray(reward) - np_reward))),
                 done_equal=bool(np.all(np.asarray(done) == np_done)))
    if step_fast is not None:  # the same environment with the fast kernels (same model, not the same bits)
        t_fast, cpu_fast = best_of(step_fast, keys, state, actions, params, repeats=reps)
        agree.update(fast_kernels_env_steps_per_s=n / t_fast, fast_kernels_cpu_seconds=cpu_fast,
                     fast_kernels_ratio=t_np / t_fast)
    return row("env_steps_numpy_same", group="env",
               what=f"one env.step (move, true scenario, sample_statistic, features, 1 Newton tracker step, bound, "
                    f"reward), vmapped over {n} episodes, jitted, f32",
               dpdjax=n / t_jax, baseline=n / t_np, units="env-steps/s",
               baseline_what=f"the same step in NumPy, vectorised over the {n} episodes (numpy_reference."
                             f"env_step_batched: PCG64 normals and gamma draws, closed-form Newton derivatives), f64",
               baseline_kind="same algorithm", target=">= 20x", target_kind="ratio", target_value=20.0,
               extra=dict(n_envs=n, seconds=t_jax, cpu_seconds=cpu_jax, numpy_seconds=t_np, numpy_cpu_seconds=cpu_np,
                          **agree))


def bench_env(sizes: Sizes) -> Dict:
    steps = sizes.env_steps
    lowered = {f"rollout_{n}": rollout_program(n, steps).lower(jax.random.PRNGKey(0))
               for n in sizes.env_n_envs}  # benchmarks.env_throughput's random-policy rollout
    lowered.update(env_loop_programs(steps))
    lowered.update(env_step_programs(sizes.env_step_n_envs, steps, fast=sizes.env_step_fast))
    log(f"env: compiling {len(lowered)} programs two at a time")
    progs = compile_all(lowered, concurrent=True)  # (their compile times are not reported as figures)
    log(f"env: one episode at a time from Python, {sizes.env_loop_steps} steps")
    base = env_python_loop(progs["loop_step"][0], progs["loop_reset"][0], sizes.env_loop_steps, steps)
    rows = []
    for n in sizes.env_n_envs:
        log(f"env: {n} episodes vmapped, {steps} steps")
        f, compile_s = progs[f"rollout_{n}"]
        t, cpu = best_of(f, jax.random.PRNGKey(1), repeats=sizes.env_repeats)
        r = dict(env_steps_per_s=n * steps / t, seconds=t, cpu_seconds=cpu, compile_s_concurrent=compile_s)
        rows.append(row(f"env_steps_{n}", group="env",
                        what=f"random policy, {n} episodes vmapped in one jitted scan (reset, obs, tracker, reward)",
                        dpdjax=r["env_steps_per_s"], baseline=base["env_steps_per_s"], units="env-steps/s",
                        baseline_what="one episode at a time, jitted step called from a Python loop",
                        baseline_kind="unvectorised",
                        target=">= 250,000 env-steps/s (absolute)", target_kind="absolute", target_value=250_000.0,
                        extra=dict(n_envs=n, steps=steps, **r, baseline=base)))
    log(f"env: one step of {sizes.env_step_n_envs} episodes, dpdjax against the batched NumPy step")
    rows.append(bench_env_step_numpy(sizes, progs["step"][0], progs["step_statistic"][0],
                                     progs["step_fast"][0] if "step_fast" in progs else None))
    return dict(rows=rows)


# ---------------------------------------------------------------------------------------
# TRAINING
# ---------------------------------------------------------------------------------------
def lower_chunk(config: TrainConfig, updates: int):
    """(lowered chunk of ``updates`` updates, its runner, hparams)."""
    hp = HParams()
    runner = init_runner(make_components(config), jax.random.PRNGKey(0), hp)
    return make_chunk(config, updates).lower(runner, hp), runner, hp


def train_throughput(config: TrainConfig, updates: int, compiled, compile_s: float, runner, hp, repeats: int) -> Dict:
    """env-steps/s of a compiled chunk of ``updates`` updates."""
    t, cpu = best_of(compiled, runner, hp, repeats=repeats)
    return dict(n_envs=config.n_envs, n_stations=config.env.n_stations, t_max=config.env.t_max,
                updates=updates, seconds=t, cpu_seconds=cpu, compile_s=compile_s,
                env_steps_per_s=updates * config.env_steps_per_update / t)


def bench_train(sizes: Sizes) -> Dict:
    train_config = PRESETS[sizes.train_preset].config
    replace_env = lambda cfg, **kw: dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, **kw))
    # (name, config, updates per chunk, timed repeats)
    jobs = [("paper", train_config, 1, sizes.repeats - 1),
            ("baseline", dataclasses.replace(train_config, n_envs=1, n_minibatches=1), sizes.train_baseline_updates, 2)]
    jobs += [(f"envs_{n}", dataclasses.replace(replace_env(train_config, t_max=sizes.scaling_t_max), n_envs=n), 1,
              1 if n >= 4096 else 2) for n in sizes.scaling_envs]
    jobs += [(f"stations_{L}", dataclasses.replace(replace_env(train_config, n_stations=L, t_max=sizes.scaling_t_max),
                                                   n_envs=sizes.scaling_stations_n_envs), 1, 1)
             for L in sizes.scaling_stations]
    # Identical configurations (e.g. 3 stations at 1024 episodes, in both tables) are measured once.
    first_of = {}
    same = {name: first_of.setdefault((cfg, upd), name) for name, cfg, upd, _ in jobs}
    jobs = [j for j in jobs if same[j[0]] == j[0]]
    lowered = {name: lower_chunk(cfg, upd) for name, cfg, upd, _ in jobs}
    progs = {}
    if not sizes.concurrent_compile:  # the reported compile time: the paper trainer compiled alone
        log(f"train: compiling the {sizes.train_preset} preset trainer")
        progs.update(compile_all({"paper": lowered["paper"][0]}, concurrent=False))
    rest = {name: low for name, (low, _, _) in lowered.items() if name not in progs}
    log(f"train: compiling {len(rest)} trainers two at a time (baseline and scaling tables)")
    progs.update(compile_all(rest, concurrent=True))
    results = {}
    for name, cfg, upd, reps in jobs:
        log(f"train: {name}: n_envs={cfg.n_envs}, n_stations={cfg.env.n_stations}, t_max={cfg.env.t_max}, "
            f"{upd} update(s) per chunk")
        _, runner, hp = lowered[name]
        results[name] = train_throughput(cfg, upd, progs[name][0], progs[name][1], runner, hp, reps)
    vec, base = results["paper"], results["baseline"]
    compile_note = ("compiled concurrently with another trainer (--quick)" if sizes.concurrent_compile
                    else "compiled alone")
    rows = [row("train_paper", group="train",
                what=f"{sizes.train_preset} preset update (rollout + VDN/IB update), n_envs={train_config.n_envs}",
                dpdjax=vec["env_steps_per_s"], baseline=base["env_steps_per_s"], units="env-steps/s",
                baseline_what="the same update at n_envs=1, n_minibatches=1 (no vectorisation)",
                baseline_kind="unvectorised",
                target=">= 20,000 env-steps/s (absolute)", target_kind="absolute", target_value=20_000.0,
                extra=dict(vectorised=vec, baseline=base)),
            row("train_compile", group="train", what=f"{sizes.train_preset} preset trainer (one-update chunk) compile",
                dpdjax=vec["compile_s"], baseline=None, units="s", target="(report)",
                extra=dict(note=compile_note))]
    by_envs = [results[same[f"envs_{n}"]] for n in sizes.scaling_envs]
    by_stations = [results[same[f"stations_{L}"]] for L in sizes.scaling_stations]
    note = (f"scaling tables: {sizes.train_preset} preset with t_max={sizes.scaling_t_max} (not "
            f"{train_config.env.t_max}) and one update per measurement, to keep the run short; their trainers "
            f"compiled two at a time, so their compile times are inflated")
    return dict(rows=rows, tables=dict(train_scaling_envs=by_envs, train_scaling_stations=by_stations,
                                       note=note if (by_envs or by_stations) else "scaling skipped (--quick)"))


# ---------------------------------------------------------------------------------------
# REPORT
# ---------------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> Dict:
    return dict(cpu=cpu_model(), cores=os.cpu_count(),
                cores_available=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                jax=jax.__version__, jaxlib=jaxlib.__version__,
                numpy=np.__version__, scipy=scipy.__version__, python=platform.python_version(),
                device=str(jax.devices()[0]), backend=jax.default_backend(),
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                loadavg_start=list(os.getloadavg()), openblas_num_threads=os.environ.get("OPENBLAS_NUM_THREADS"),
                xla_flags=os.environ.get("XLA_FLAGS", ""),
                # A persistent compilation cache (set by the test suite) makes compile times cache loads.
                compilation_cache_dir=jax.config.jax_compilation_cache_dir)


def fmt(x) -> str:
    if x is None:
        return "-"
    if x >= 1e4:
        return f"{x:,.0f}"
    if x >= 100:
        return f"{x:.0f}"
    return f"{x:.3g}"


def print_table(result: Dict) -> None:
    m = result["machine"]
    print(f"\n{m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['device']}), {m['date']}, "
          f"load {m['loadavg_start'][0]:.2f} -> {m['loadavg_end'][0]:.2f}"
          + (", QUICK sizes" if result["quick"] else ""))
    head = (f"{'row':<28} {'dpdjax':>14} {'baseline':>12} {'ratio':>10}  {'baseline kind':<14} {'target':<34} "
            f"{'met':<4} units")
    print(head)
    print("-" * len(head))
    for r in result["rows"]:
        met = "-" if r["met"] is None else ("yes" if r["met"] else "no")
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:,.1f}x"
        print(f"{r['name']:<28} {fmt(r['dpdjax']):>14} {fmt(r['baseline']):>12} {ratio:>10}  "
              f"{r['baseline_kind'] or '-':<14} {r['target']:<34} {met:<4} {r['units']}")
    for r in result["rows"]:
        e = r["extra"]
        if r["name"] == "dpd_estimate":
            print(f"  dpd_estimate: RMSE dpdjax {e['rmse_dpdjax_m']:.3f} m ({e['realisations']} realisations), "
                  f"on the same {e['numpy_realisations']}: dpdjax {e['rmse_dpdjax_same_subset_m']:.3f} m, "
                  f"NumPy {e['rmse_numpy_m']:.3f} m (max difference {e['max_estimate_diff_same_subset_m']:.2g} m); "
                  f"bound {e['error_bound_m']:.3f} m")
        if r["name"] == "dpd_estimate_numpy_same":
            print(f"  dpd_estimate_numpy_same: on the same {e['numpy_realisations']} realisations RMSE dpdjax "
                  f"{e['rmse_dpdjax_same_subset_m']:.3f} m, NumPy {e['rmse_numpy_m']:.3f} m (max difference "
                  f"{e['max_estimate_diff_same_subset_m']:.2g} m)")
            if "dpdjax_lax_map_estimates_per_s" in e:
                print(f"  dpd_estimate_numpy_same: dpdjax under lax.map (batches of {e['dpdjax_lax_map_batch']}) "
                      f"{e['dpdjax_lax_map_estimates_per_s']:,.0f} estimates/s, {e['dpdjax_lax_map_ratio']:.1f}x the "
                      f"NumPy estimator")
        if r["name"] == "env_steps_numpy_same":
            print(f"  env_steps_numpy_same: fed dpdjax's draws, the NumPy step differs by at most "
                  f"{e['max_abs_diff_central']:.2g} in the central observation, {e['max_estimate_diff_m']:.2g} m in "
                  f"the estimate, {e['max_rel_diff_bound']:.2g} relative in the bound")
            if "fast_kernels_env_steps_per_s" in e:
                print(f"  env_steps_numpy_same: with EnvConfig().fast() {e['fast_kernels_env_steps_per_s']:,.0f} "
                      f"env-steps/s, {e['fast_kernels_ratio']:.1f}x the NumPy step")
        if r["name"] == "dpd_cost":
            ns = e["ns_per_element"]
            print(f"  dpd_cost: {e['gflops']:.2f} GFLOP/s by the model {e['flop_model']} ({e['flops_per_eval']} FLOP), "
                  f"{100 * e['fraction_of_matmul']:.1f}% of the f32 matmul rate {e['matmul_gflops']:.1f} GFLOP/s; "
                  f"elementwise f32 ns/element: sin+cos {ns['sin_cos']:.2f}, exp {ns['exp']:.2f}, "
                  f"mul+add {ns['mul_add']:.2f}")
        if r["name"].startswith("crlb"):
            print(f"  {r['name']}: max relative difference from the NumPy f64 reference "
                  f"{e['max_rel_diff_vs_numpy']:.2g}")
        if r["name"] == "crlb_error_bounds_numpy_same":
            print(f"  crlb_error_bounds_numpy_same: against the same NumPy code in float32 "
                  f"{e['ratio_vs_numpy_f32']:.1f}x")
    t = result.get("tables", {})
    for key, label in (("train_scaling_envs", "n_envs"), ("train_scaling_stations", "n_stations")):
        if t.get(key):
            print(f"\ntraining env-steps/s vs {label} ({t['note']}):")
            for e in t[key]:
                print(f"  {label}={e[label]:<6} {e['env_steps_per_s']:>10,.0f} env-steps/s   "
                      f"(update {e['seconds']:.2f} s, compile {e['compile_s']:.1f} s)")


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny sizes: checks that every row runs (compile-bound)")
    p.add_argument("--only", choices=GROUPS, nargs="+", help="run only these groups")
    p.add_argument("--out", default=DEFAULT_OUT, help="JSON output path (default benchmarks/results.json)")
    a = p.parse_args(argv)
    sizes = QUICK if a.quick else FULL
    groups = tuple(g for g in GROUPS if g in a.only) if a.only else GROUPS
    t_start = time.perf_counter()
    heap = ref.heap_temporaries()  # NumPy timed at its best (numpy_reference.heap_temporaries)
    result = dict(machine=dict(machine_info(), numpy_temporaries_on_heap=heap), quick=a.quick, groups=list(groups), sizes=dataclasses.asdict(sizes),
                  rows=[], tables={})
    bench = dict(crlb=bench_crlb, dpd=bench_dpd, env=bench_env, train=bench_train)
    for g in groups:
        t_group = time.perf_counter()
        out = bench[g](sizes)
        result.setdefault("group_wall_s", {})[g] = time.perf_counter() - t_group
        result["rows"] += out["rows"]
        result["tables"].update(out.get("tables", {}))
        result["machine"].update(out.get("machine", {}))
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    result["wall_s"] = time.perf_counter() - t_start
    print_table(result)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    atomic_write_json(a.out, result, indent=1)
    print(f"\nwrote {a.out} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
