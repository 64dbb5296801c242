"""Where the time goes: one environment step (vmapped over episodes) and one paper-preset update.

    python -m benchmarks.breakdown [--n-envs 1024] [--out benchmarks/profile.json] [--quick]

Each piece is jitted on its own, fed the inputs it sees inside ``LocationEnv.step`` (or the
trainer's ``update_step``), and timed best-of-N after compilation; the whole step (update) is
timed the same way. Pieces fused inside the whole step can overlap, so their sum need not equal
the whole exactly. For a timeline of one call, wrap it in ``jax.profiler.trace(dir)`` and open
the trace in Perfetto/TensorBoard.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys

if __package__ in (None, ""):  # run as a script: python benchmarks/breakdown.py
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import argparse
import datetime
import json
import time
from typing import Dict, List, Tuple

import jax
import jax.numpy as jnp
import optax

from benchmarks.env_throughput import make_rollout
from dpdjax.crlb import error_bound
from dpdjax.env import EnvConfig, LocationEnv, known_scenario
from dpdjax.estimator import refine
from dpdjax.physics import sample_statistic
from dpdjax.train import (PRESETS, SAMPLE, HParams, compute_targets, init_carry, init_runner, loss_fn,
                          make_chunk, make_learner, make_optimizer, network_step, rollout)

DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "profile.json")


def timed(fn, *args, repeats: int = 5) -> Tuple[float, float]:
    """Best (wall, process CPU) seconds of ``repeats`` calls of the jitted ``fn(*args)`` after a warm-up.

    The CPU time (all threads of this process) is reported beside the wall time: on a shared,
    oversubscribed machine it is the steadier measure of where the work goes.
    """
    jax.block_until_ready(fn(*args))
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu


def log(msg: str) -> None:
    print(msg, flush=True)


# ---------------------------------------------------------------------------------------
# ONE ENVIRONMENT STEP
# ---------------------------------------------------------------------------------------
def profile_env_step(n_envs: int, repeats: int) -> List[Dict]:
    env = LocationEnv(EnvConfig())
    params = env.default_params()
    world = params.world
    L, A = env.config.n_stations, env.config.n_actions
    h = world.half_extent
    bounds = ((-h, h), (-h, h))
    vm = lambda f, in_axes: jax.jit(jax.vmap(f, in_axes=in_axes))
    key = jax.random.PRNGKey(0)
    k_reset, k_act, k_step = jax.random.split(key, 3)
    obs, state = vm(env.reset, (0, None))(jax.random.split(k_reset, n_envs), params)
    actions = jax.random.randint(k_act, (n_envs, L), 0, A)
    keys = jax.random.split(k_step, n_envs)

    # The inputs of each piece, computed once (the same sequence as LocationEnv.step).
    stations = vm(lambda s, a, w: env.move(s, a, w), (0, 0, None))(state.stations, actions, world)
    truth = vm(lambda s, w: w.scenario(s), (0, None))(stations, world)
    u, noise_hat = vm(sample_statistic, (0, 0))(keys, truth)
    known = vm(lambda s, nh, w: known_scenario(w, s, nh), (0, 0, None))(stations, noise_hat, world)
    estimate = vm(lambda uu, kn, p: refine(uu, kn, p, radius=200.0, n_iter=env.config.n_track, bounds=bounds),
                  (0, 0, 0))(u, known, state.estimate)
    dof = float((truth.n_snapshots - 1) * truth.n_bins * truth.n_elements)

    pieces = [
        ("move (actions, clip, forbidden disc)", vm(lambda s, a, w: env.move(s, a, w), (0, 0, None)),
         (state.stations, actions, world)),
        ("true scenario (gains, noise field, array axes)", vm(lambda s, w: w.scenario(s), (0, None)),
         (stations, world)),
        ("signal sampling: sample_statistic (all)", vm(sample_statistic, (0, 0)), (keys, truth)),
        ("  of which the noise-estimate gamma draw", vm(lambda k: jax.random.gamma(k, dof, (L,)), (0,)), (keys,)),
        ("known scenario", vm(lambda s, nh, w: known_scenario(w, s, nh), (0, 0, None)), (stations, noise_hat, world)),
        ("DPD tracker: refine, 1 Newton step", vm(lambda uu, kn, p: refine(uu, kn, p, radius=200.0,
                                                                           n_iter=env.config.n_track, bounds=bounds),
                                                  (0, 0, 0)), (u, known, state.estimate)),
        ("observation features (SNR, bearing, positions)",
         vm(lambda uu, kn, t, e, w: env._observe(uu, kn, t + 1, e, w), (0, 0, 0, 0, None)),
         (u, known, state.t, estimate, world)),
        ("reward: error_bound (closed-form CRLB) + log", vm(lambda tr: env.reward(error_bound(tr)), (0,)), (truth,)),
        ("info (in_low_snr, estimate error)",
         vm(lambda s, e, w: (w.in_low_snr(s), jnp.linalg.norm(e - w.emitter)), (0, 0, None)),
         (stations, estimate, world)),
    ]
    step = vm(lambda k, s, a, p: env.step(k, s, a, p), (0, 0, 0, None))
    log(f"profile: env step pieces, {n_envs} episodes")
    (w_step, c_step) = timed(step, keys, state, actions, params, repeats=repeats)
    reset = vm(env.reset, (0, None))
    T = env.config.t_max
    pieces.append((f"env.reset (whole-map DPD grid search), once per episode: per {T} steps", reset, (keys, params)))
    out = []
    for i, (name, fn, args) in enumerate(pieces):
        w, c = timed(fn, *args, repeats=repeats)
        per = n_envs * (T if i == len(pieces) - 1 else 1)  # the reset is amortised over an episode
        out.append(dict(piece=name, seconds=w, cpu_seconds=c, us_per_env_step=1e6 * w / per,
                        cpu_us_per_env_step=1e6 * c / per, fraction=w * n_envs / per / w_step,
                        cpu_fraction=c * n_envs / per / c_step))
    out.insert(len(out) - 1, dict(piece="whole env.step (one jit)", seconds=w_step, cpu_seconds=c_step,
                                  us_per_env_step=1e6 * w_step / n_envs, cpu_us_per_env_step=1e6 * c_step / n_envs,
                                  fraction=1.0, cpu_fraction=1.0))
    return out


# ---------------------------------------------------------------------------------------
# ONE PAPER-PRESET UPDATE
# ---------------------------------------------------------------------------------------
def gradient_steps(learner, params, opt_state, traj, targets, key, hp):
    """The n_epochs x n_minibatches gradient steps of ``dpdjax.train.update_step``."""
    cfg = learner.config
    opt = make_optimizer(hp)
    mb = cfg.n_envs // cfg.n_minibatches

    def epoch(carry, k):
        perm = jax.random.permutation(k, cfg.n_envs).reshape(cfg.n_minibatches, mb)

        def minibatch(carry, idx):
            params, opt_state = carry
            take = lambda x: jnp.take(x, idx, axis=1)
            grads = jax.grad(lambda p: loss_fn(p, learner, jax.tree.map(take, traj), jax.tree.map(take, targets),
                                               hp)[0])(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        return jax.lax.scan(minibatch, carry, perm)[0], None

    return jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, cfg.n_epochs))[0]


def profile_update(preset: str, repeats: int) -> List[Dict]:
    config = PRESETS[preset]
    learner = make_learner(config)
    hp = HParams()
    runner = init_runner(learner, jax.random.PRNGKey(0), hp)
    n, T = config.n_envs, config.env.t_max
    key = jax.random.PRNGKey(1)
    log(f"profile: {preset} preset update (n_envs={n}, t_max={T})")
    roll = jax.jit(lambda p, k: rollout(learner, p, k, n_envs=n, mode=SAMPLE))
    traj = roll(runner.params, key)
    targets_fn = jax.jit(lambda p, tr, hp: compute_targets(learner, p, tr, hp))
    targets = targets_fn(runner.params, traj, hp)
    grads_fn = jax.jit(lambda p, o, tr, tg, k, hp: gradient_steps(learner, p, o, tr, tg, k, hp))

    def policy_forward(p, tr):  # the rollout's network calls alone, on the rollout's observations
        def body(carry, inp):
            obs, first, eps = inp
            carry, logits, _, _, _ = network_step(learner, p, carry, obs, first, eps, with_critic=False)
            return carry, logits
        return jax.lax.scan(body, init_carry(config, n), (tr.obs, tr.first, tr.eps))[1]

    env_only = make_rollout(learner.env, learner.env.default_params(), n, T)
    chunk = make_chunk(config, 1)

    steps = config.n_epochs * config.n_minibatches
    rows = [("rollout (reset + t_max env steps + policy)", roll, (runner.params, key)),
            ("  of which the environment alone (random policy)", env_only, (key,)),
            ("  of which the policy networks alone (encoder + actor GRUs)", jax.jit(policy_forward),
             (runner.params, traj)),
            ("targets (critic/actor forward over the rollout, TD(lambda))", targets_fn, (runner.params, traj, hp)),
            (f"gradient steps ({config.n_epochs} epochs x {config.n_minibatches} minibatches, BPTT over t_max)",
             grads_fn, (runner.params, runner.opt_state, traj, targets, key, hp)),
            ("whole update (one jit: make_chunk(config, 1))", chunk, (runner, hp))]
    times = [(name,) + timed(fn, *args, repeats=repeats) for name, fn, args in rows]
    w_up, c_up = times[-1][1], times[-1][2]
    return [dict(piece=name, seconds=w, cpu_seconds=c, fraction=w / w_up, cpu_fraction=c / c_up,
                 env_steps_per_s=n * T / w, gradient_steps=steps) for name, w, c in times]


def print_profile(title: str, rows: List[Dict], per_step: bool) -> None:
    print(f"\n{title}")
    for r in rows:
        extra = (f"{r['us_per_env_step']:8.2f} us/env-step" if per_step
                 else f"{r['env_steps_per_s']:>10,.0f} env-steps/s")
        print(f"  {r['piece']:<74} wall {1e3 * r['seconds']:9.2f} ms {100 * r['fraction']:6.1f}%   "
              f"cpu {1e3 * r['cpu_seconds']:9.2f} ms {100 * r['cpu_fraction']:6.1f}%   {extra}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-envs", type=int, default=1024)
    p.add_argument("--preset", default="paper")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="64 episodes and the test preset")
    p.add_argument("--out", default=DEFAULT_OUT)
    a = p.parse_args(argv)
    n_envs, preset = (64, "test") if a.quick else (a.n_envs, a.preset)
    load0 = os.getloadavg()
    env_rows = profile_env_step(n_envs, a.repeats)
    upd_rows = profile_update(preset, max(2, a.repeats - 2))
    result = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  device=str(jax.devices()[0]), jax=jax.__version__, cpu_count=os.cpu_count(),
                  loadavg_start=list(load0), loadavg_end=list(os.getloadavg()), n_envs=n_envs, preset=preset,
                  env_step=env_rows, update=upd_rows)
    print_profile(f"env.step, vmapped over {n_envs} episodes (best of {a.repeats}; % of the whole step, "
                  "per env-step):", env_rows, True)
    print_profile(f"{preset} preset update (% of the whole update):", upd_rows, False)
    print(f"\nload average {load0[0]:.2f} -> {result['loadavg_end'][0]:.2f}")
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
