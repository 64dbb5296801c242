"""The environment's fast path against its reference and a peer, in one process.

    python -m benchmarks.env_fast [--n-envs 1024 4096] [--steps 100] [--rounds 5] [--out benchmarks/env_fast.json]
    python -m benchmarks.env_fast --quick --out /tmp/env_fast.json     # tiny sizes (the test uses it)

Three random-policy rollout programs, each ``n_envs`` episodes of ``steps`` steps as one jitted
``lax.scan`` with the reset included, compiled first and then timed in interleaved rounds (every
round times each program once, so a change of load hits all of them alike; the figure is the
best round):

* ``reference``: :func:`dpdjax.env.random_rollout` of the ``paper`` preset's ``EnvConfig`` with
  the reference kernels (``jnp.exp`` phase factors, the FFT-table reset search, the autodiff
  Newton step);
* ``fast``: the same environment with ``EnvConfig.fast()`` (:data:`dpdjax.env.FAST_KERNELS`),
  tested against the reference in ``tests/test_fast_kernels.py``;
* ``jaxmarl_mpe_simple_spread``: JaxMARL's ``MPE_simple_spread_v3`` (3 agents, discrete
  actions) under a uniform random policy, vmapped the same way, its observations and rewards
  consumed like ours (the peer row; skipped with a note if jaxmarl is not installed).

In every program the observations, the reward and (ours) the DPD estimate enter the returned
value, so XLA cannot drop them as dead code. One env-step is one step of one episode. Writes the
rows and the ratios fast / reference and ours / peer to ``--out`` (JSON) and prints a table.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import datetime
import functools
import platform
import sys
import time
from typing import Callable, Dict, List

import jax
import jax.numpy as jnp

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax.env import FAST_KERNELS, LocationEnv, random_rollout
from dpdjax.runio import atomic_write_json
from dpdjax.timing import interleaved

DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "env_fast.json")


def dpdjax_program(fast: bool, n_envs: int, steps: int) -> Callable:
    """``key -> [steps]`` mean reward per step of the paper preset's environment (reset included)."""
    cfg = PRESETS["paper"].config.env
    env = LocationEnv(cfg.fast() if fast else cfg)
    return jax.jit(functools.partial(random_rollout, env, env.default_params(), n_envs=n_envs, steps=steps))


def jaxmarl_program(n_envs: int, steps: int) -> Callable | None:
    """The same measurement on JaxMARL's MPE simple_spread, or None without jaxmarl."""
    try:
        import jaxmarl
    except ImportError:
        return None
    env = jaxmarl.make("MPE_simple_spread_v3")
    agents = env.agents
    n_actions = env.action_space(agents[0]).n

    def rollout(key):
        k0, key = jax.random.split(key)
        _, state = jax.vmap(env.reset)(jax.random.split(k0, n_envs))

        def body(state, k):
            ka, ks = jax.random.split(k)
            acts = jax.random.randint(ka, (len(agents), n_envs), 0, n_actions)
            actions = {a: acts[i] for i, a in enumerate(agents)}
            obs, state, rew, done, info = jax.vmap(env.step)(jax.random.split(ks, n_envs), state, actions)
            consumed = sum(jnp.sum(o) for o in obs.values())
            return state, sum(jnp.mean(r) for r in rew.values()) + 0.0 * consumed

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    return jax.jit(rollout)


def measure(n_envs: int, steps: int, rounds: int, log: Callable[[str], None] = print) -> List[Dict]:
    """One row per program at ``n_envs`` episodes: compile time and the best of ``rounds``
    interleaved timings."""
    key = jax.random.PRNGKey(0)
    programs = {"reference": dpdjax_program(False, n_envs, steps), "fast": dpdjax_program(True, n_envs, steps)}
    peer = jaxmarl_program(n_envs, steps)
    if peer is not None:
        programs["jaxmarl_mpe_simple_spread"] = peer
    compiled, compile_s = {}, {}
    for name, prog in programs.items():
        t0 = time.perf_counter()
        compiled[name] = prog.lower(key).compile()
        jax.block_until_ready(compiled[name](key))  # the first run (allocations) is not timed
        compile_s[name] = time.perf_counter() - t0
        log(f"  n_envs={n_envs} {name}: compiled in {compile_s[name]:.1f} s")
    keys = [jax.random.PRNGKey(r + 1) for r in range(rounds)]  # made before the clock starts
    rounds_s = interleaved({name: (lambda r, f=f: f(keys[r])) for name, f in compiled.items()}, rounds)
    rows = []
    for name, wall_cpu in rounds_s.items():
        ts = [wall for wall, _ in wall_cpu]
        best = min(ts)
        rows.append(dict(program=name, n_envs=n_envs, steps=steps, best_s=best, round_s=ts,
                         compile_s=compile_s[name], env_steps_per_s=n_envs * steps / best,
                         us_per_env_step=best / (n_envs * steps) * 1e6))
    by = {r["program"]: r for r in rows}
    for r in rows:
        r["vs_reference"] = by["reference"]["best_s"] / r["best_s"]
        if "jaxmarl_mpe_simple_spread" in by:
            r["vs_jaxmarl_mpe"] = by["jaxmarl_mpe_simple_spread"]["best_s"] / r["best_s"]
    return rows


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__)
    p.add_argument("--n-envs", type=ranged(int, 1), nargs="+", default=[1024, 4096])
    p.add_argument("--steps", type=ranged(int, 1), default=100)
    p.add_argument("--rounds", type=ranged(int, 1), default=5)
    p.add_argument("--quick", action="store_true", help="tiny sizes: 16 episodes x 4 steps, 2 rounds")
    p.add_argument("--out", default=DEFAULT_OUT)
    a = p.parse_args(argv)
    n_envs, steps, rounds = ([16], 4, 2) if a.quick else (a.n_envs, a.steps, a.rounds)
    load0 = os.getloadavg()[0]
    rows = [row for n in n_envs for row in measure(n, steps, rounds)]
    load1 = os.getloadavg()[0]
    print(f"\nrandom-policy rollouts, {steps} steps, reset included; best of {rounds} interleaved rounds "
          f"(load {load0:.2f} -> {load1:.2f})")
    print(f"  {'program':<28} {'episodes':>8} {'env-steps/s':>13} {'us/env-step':>12} {'vs reference':>13} "
          f"{'vs JaxMARL MPE':>15}")
    for r in rows:
        peer = f"{r['vs_jaxmarl_mpe']:.2f}x" if "vs_jaxmarl_mpe" in r else "-"
        print(f"  {r['program']:<28} {r['n_envs']:8d} {r['env_steps_per_s']:13,.0f} {r['us_per_env_step']:12.2f} "
              f"{r['vs_reference']:12.2f}x {peer:>15}")
    atomic_write_json(a.out, dict(
        rows=rows, fast_kernels=FAST_KERNELS, env_config="PRESETS['paper'].config.env",
        device=str(jax.devices()[0]), machine=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
        jax_version=jax.__version__, load_average=[load0, load1],
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
