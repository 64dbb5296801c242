"""Where the time goes: one environment step (vmapped over episodes) and one paper-preset update.

    python -m benchmarks.breakdown [--n-envs 1024] [--out benchmarks/profile.json] [--quick]

Every piece is the library's own function, jitted (and vmapped over episodes) on its own, fed
the inputs it sees inside ``LocationEnv.step`` (or the trainer's ``update_step``), and timed
best-of-N after compilation (:func:`dpdjax.timing.best_of`):

* env step: ``env.move``, ``world.scenario``, ``env.sense``, ``env.track``, ``env.observe``,
  ``env.reward(env.true_bound(...))`` and the step's info, then the whole ``env.step``, and
  ``env.reset`` amortised over an episode;
* fast-path candidates: the reference environment, each of ``dpdjax.env.FAST_KERNELS`` alone
  and all of them, as whole random-policy rollouts timed in interleaved rounds, and the normal
  draws by ``jax.random.normal`` against ``dpdjax.rng.normal``;
* update: ``dpdjax.train.rollout`` (and, inside it, the environment alone,
  ``dpdjax.env.random_rollout``, and the policy networks alone), ``compute_targets``, one
  ``gradient_step`` on one minibatch (an update does n_epochs x n_minibatches of them), and the
  whole update (``update_step`` in ``make_chunk(config, 1)``).

Pieces fused inside the whole step can overlap, so their sum need not equal the whole exactly.
For a timeline of one call, wrap it in ``jax.profiler.trace(dir)`` and open the trace in
Perfetto/TensorBoard.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import datetime
import sys
from typing import Dict, List

import jax
import jax.numpy as jnp

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax import rng
from dpdjax.env import FAST_KERNELS, EnvConfig, LocationEnv, random_rollout
from dpdjax.runio import atomic_write_json
from dpdjax.timing import best_of, interleaved_best
from dpdjax.train import (SAMPLE, compute_targets, gradient_step, init_carry, init_runner, make_chunk,
                          make_components, network_step, rollout)

DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "profile.json")


def log(msg: str) -> None:
    print(msg, flush=True)


# ---------------------------------------------------------------------------------------
# ONE ENVIRONMENT STEP
# ---------------------------------------------------------------------------------------
def profile_env_step(n_envs: int, repeats: int, env_config: EnvConfig = EnvConfig()) -> List[Dict]:
    """The pieces of one ``env.step`` of ``env_config`` (default: the reference kernels),
    vmapped over ``n_envs`` episodes, each jitted alone; rows as printed by :func:`print_profile`."""
    env = LocationEnv(env_config)
    params = env.default_params()
    world = params.world
    L, A, T = env.config.n_stations, env.config.n_actions, env.config.t_max
    vm = lambda f, in_axes: jax.jit(jax.vmap(f, in_axes=in_axes))
    key = jax.random.PRNGKey(0)
    k_reset, k_act, k_step = jax.random.split(key, 3)
    reset = vm(env.reset, (0, None))
    obs, state = reset(jax.random.split(k_reset, n_envs), params)
    actions = jax.random.randint(k_act, (n_envs, L), 0, A)
    keys = jax.random.split(k_step, n_envs)

    move = vm(env.move, (0, 0, None))
    scenario = vm(lambda s, w: w.scenario(s), (0, None))
    sense = vm(env.sense, (0, None, 0))
    track = vm(env.track, (0, 0, 0, None))
    observe = vm(env.observe, (0, 0, 0, 0, None))
    reward = vm(lambda s, truth, w: env.reward(env.true_bound(w, s, truth)), (0, 0, None))
    info = vm(lambda s, e, w: (w.in_low_snr(s), jnp.linalg.norm(e - w.emitter)), (0, 0, None))
    step = vm(env.step, (0, 0, 0, None))

    # The inputs of each piece, computed once, in the order env.step calls them.
    stations = move(state.stations, actions, world)
    truth = scenario(stations, world)
    u, known = sense(keys, world, truth)
    estimate = track(u, known, state.estimate, world)

    pieces = [
        ("env.move (actions, clip, forbidden disc)", move, (state.stations, actions, world)),
        ("world.scenario: true scenario (gains, noise field, array axes)", scenario, (stations, world)),
        ("env.sense: sample_statistic + known scenario", sense, (keys, world, truth)),
        (f"env.track: DPD tracker, {env.config.n_track} Newton step(s)", track, (u, known, state.estimate, world)),
        ("env.observe: features (SNR, bearing, positions)", observe, (u, known, state.t + 1, estimate, world)),
        ("env.reward(env.true_bound): closed-form CRLB + log", reward, (stations, truth, world)),
        ("info (in_low_snr, estimate error)", info, (stations, estimate, world)),
    ]
    log(f"profile: env step pieces, {n_envs} episodes")
    w_step, c_step = best_of(step, keys, state, actions, params, repeats=repeats)
    pieces.append((f"env.reset (whole-map DPD grid search), once per episode: per {T} steps", reset, (keys, params)))
    out = []
    for i, (name, fn, args) in enumerate(pieces):
        w, c = best_of(fn, *args, repeats=repeats)
        per = n_envs * (T if i == len(pieces) - 1 else 1)  # the reset is amortised over an episode
        out.append(dict(piece=name, seconds=w, cpu_seconds=c, us_per_env_step=1e6 * w / per,
                        cpu_us_per_env_step=1e6 * c / per, fraction=w * n_envs / per / w_step,
                        cpu_fraction=c * n_envs / per / c_step))
    out.insert(len(out) - 1, dict(piece="whole env.step (one jit)", seconds=w_step, cpu_seconds=c_step,
                                  us_per_env_step=1e6 * w_step / n_envs, cpu_us_per_env_step=1e6 * c_step / n_envs,
                                  fraction=1.0, cpu_fraction=1.0))
    return out


# ---------------------------------------------------------------------------------------
# THE ENVIRONMENT'S FAST-PATH CANDIDATES, ONE BY ONE AGAINST THE REFERENCE
# ---------------------------------------------------------------------------------------
def env_candidates(env_config: EnvConfig) -> Dict[str, EnvConfig]:
    """The reference configuration, each fast kernel alone, and all of them (``.fast()``)."""
    out = {"reference": env_config}
    for field, value in FAST_KERNELS.items():
        out[f"{field}={value}"] = dataclasses.replace(env_config, **{field: value})
    out["fast (all of them)"] = env_config.fast()
    return out


def profile_candidates(n_envs: int, steps: int, repeats: int, env_config: EnvConfig = EnvConfig()) -> List[Dict]:
    """env-steps/s of a ``steps``-step random-policy rollout (:func:`dpdjax.env.random_rollout`:
    reset, steps, observations and rewards consumed) for each of :func:`env_candidates`, all
    compiled first and then timed in interleaved rounds in this process; plus the normal draws
    of one step by ``jax.random.normal`` (the reference) and by :func:`dpdjax.rng.normal`
    (the same numbers). Ratios are against the reference measured in the same rounds."""
    programs = {}
    for name, cfg in env_candidates(env_config).items():
        env = LocationEnv(cfg)
        params = env.default_params()
        programs[name] = jax.jit(lambda k, env=env, params=params: random_rollout(env, params, k, n_envs=n_envs,
                                                                                    steps=steps))
    world = LocationEnv(env_config).default_params().world
    L, J, M = env_config.n_stations, world.freqs.shape[-1], world.n_elements  # the step's statistic [L, J, M]
    keys = jax.random.split(jax.random.PRNGKey(2), n_envs)
    draws = {"normal draws of one step [2, L, J, M]: jax.random.normal": (
                 jax.jit(jax.vmap(lambda k: jax.random.normal(k, (2, L, J, M)))), keys),
             "normal draws of one step [2, L, J, M]: dpdjax.rng.normal (same numbers)": (
                 jax.jit(jax.vmap(lambda k: rng.normal(k, (2, L, J, M)))), keys)}
    key = jax.random.PRNGKey(1)
    # interleaved rounds (load changes hit every candidate alike), one timed call each per round
    best = interleaved_best({**{name: (fn, (key,)) for name, fn in programs.items()},
                             **{name: (fn, (arg,)) for name, (fn, arg) in draws.items()}}, rounds=repeats, repeats=1)
    ref = best["reference"][0]
    ref_draw = best[next(iter(draws))][0]
    rows = []
    for name in list(programs) + list(draws):
        w, c = best[name]
        is_env = name in programs
        rows.append(dict(candidate=name, seconds=w, cpu_seconds=c,
                         env_steps_per_s=n_envs * steps / w if is_env else None,
                         us_per_env_step=1e6 * w / (n_envs * (steps if is_env else 1)),
                         speedup_vs_reference=(ref if is_env else ref_draw) / w))
    return rows


# ---------------------------------------------------------------------------------------
# ONE PAPER-PRESET UPDATE
# ---------------------------------------------------------------------------------------
def profile_update(preset: str, repeats: int) -> List[Dict]:
    config, hp = PRESETS[preset].config, PRESETS[preset].hparams
    parts = make_components(config)
    runner = init_runner(parts, jax.random.PRNGKey(0), hp)
    n, T = config.n_envs, config.env.t_max
    mb = n // config.n_minibatches
    steps = config.n_epochs * config.n_minibatches
    key = jax.random.PRNGKey(1)
    log(f"profile: {preset} preset update (n_envs={n}, t_max={T})")
    roll = jax.jit(lambda p, k: rollout(parts, p, k, n_envs=n, mode=SAMPLE))
    traj = roll(runner.params, key)
    targets_fn = jax.jit(lambda p, tr, hp: compute_targets(parts, p, tr, hp))
    targets = targets_fn(runner.params, traj, hp)
    grad_fn = jax.jit(lambda p, o, tr, tg, hp, idx: gradient_step(parts, p, o, tr, tg, hp, idx))
    idx = jax.random.permutation(key, n)[:mb]  # one minibatch, as update_step draws them
    env_only = jax.jit(lambda k: random_rollout(parts.env, parts.env.default_params(), k, n_envs=n, steps=T))

    def policy_forward(p, tr):  # the rollout's network calls alone, on the rollout's observations
        def body(carry, inp):
            obs, first, eps = inp
            carry, logits, _, _, _ = network_step(parts, p, carry, obs, first, eps, with_critic=False)
            return carry, logits
        return jax.lax.scan(body, init_carry(config, n), (tr.obs, tr.first, tr.eps))[1]

    rows = [("rollout (reset + t_max env steps + policy)", roll, (runner.params, key)),
            ("  of which the environment alone (random_rollout)", env_only, (key,)),
            ("  of which the policy networks alone (encoder + actor GRUs)", jax.jit(policy_forward),
             (runner.params, traj)),
            ("compute_targets (critic/actor forward over the rollout, TD(lambda))", targets_fn,
             (runner.params, traj, hp)),
            (f"gradient_step: one minibatch of {mb} episodes (BPTT over t_max)", grad_fn,
             (runner.params, runner.opt_state, traj, targets, hp, idx)),
            ("whole update (update_step, one jit: make_chunk(config, 1))", make_chunk(config, 1), (runner, hp))]
    times = [(name,) + best_of(fn, *args, repeats=repeats) for name, fn, args in rows]
    # The update's gradient phase: n_epochs x n_minibatches of the measured gradient_step.
    _, w_one, c_one = times[-2]
    times.insert(-1, (f"  gradient phase: {steps} x gradient_step ({config.n_epochs} epoch(s) x "
                      f"{config.n_minibatches} minibatch(es); derived)", steps * w_one, steps * c_one))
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
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n-envs", type=ranged(int, 1), default=1024)
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    p.add_argument("--repeats", type=ranged(int, 1), default=5)
    p.add_argument("--quick", action="store_true", help="64 episodes and the test preset")
    p.add_argument("--env-kernels", choices=("reference", "fast"), default="reference",
                   help="the kernels of the profiled env.step: EnvConfig() or EnvConfig().fast()")
    p.add_argument("--out", default=DEFAULT_OUT)
    a = p.parse_args(argv)
    n_envs, preset = (64, "test") if a.quick else (a.n_envs, a.preset)
    load0 = os.getloadavg()
    env_config = EnvConfig().fast() if a.env_kernels == "fast" else EnvConfig()
    env_rows = profile_env_step(n_envs, a.repeats, env_config)
    steps = 10 if a.quick else 100
    cand_rows = profile_candidates(n_envs, steps, a.repeats, PRESETS[preset].config.env)
    upd_rows = profile_update(preset, max(2, a.repeats - 2))
    result = dict(date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  device=str(jax.devices()[0]), jax=jax.__version__, cpu_count=os.cpu_count(),
                  loadavg_start=list(load0), loadavg_end=list(os.getloadavg()), n_envs=n_envs, preset=preset,
                  env_kernels=a.env_kernels, env_step=env_rows, update=upd_rows, env_candidates=cand_rows, candidate_steps=steps)
    print_profile(f"env.step, vmapped over {n_envs} episodes (best of {a.repeats}; % of the whole step, "
                  "per env-step):", env_rows, True)
    print_profile(f"{preset} preset update (% of the whole update):", upd_rows, False)
    print(f"\nfast-path candidates ({n_envs} episodes x {steps} steps, random policy; best of {a.repeats} "
          "interleaved rounds):")
    for r in cand_rows:
        rate = f"{r['env_steps_per_s']:>10,.0f} env-steps/s" if r["env_steps_per_s"] else " " * 22
        print(f"  {r['candidate']:<74} {rate} {r['us_per_env_step']:8.2f} us  x{r['speedup_vs_reference']:.2f}")
    print(f"\nload average {load0[0]:.2f} -> {result['loadavg_end'][0]:.2f}")
    atomic_write_json(a.out, result, indent=1)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
