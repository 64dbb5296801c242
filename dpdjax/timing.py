"""Timing of jitted programs, shared by the experiments and the benchmarks.

* :func:`timed` compiles a function ahead of time once per (name, argument shapes) and reports
  compile and run seconds separately (experiments: outputs plus their cost).
* :func:`best_of` times repeated calls after a warm-up and keeps the best wall and process-CPU
  seconds (benchmarks: steady-state throughput).
* :func:`interleaved` and :func:`interleaved_best` time several programs in rounds that take
  them in turn, so that the machine's drift (this 2-core VM's speed moves by tens of percent
  within minutes) falls on every side of a ratio: the raw (wall, CPU) seconds of every call,
  or the best of each after :func:`best_of` in every round.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Dict, List, Mapping, Tuple

import jax
import jax.numpy as jnp

# XLA options for tiny test-sized programs: backend optimisation level 0 halves compile time on
# CPU (compile time dominates at that size; such timings are not for reporting).
FAST_COMPILE = {"xla_backend_optimization_level": 0}

_COMPILED: Dict[Any, Tuple[Any, float]] = {}


def timed(name: Any, fn: Callable, args: tuple, *, fast: bool = False):
    """Run ``fn(*args)`` compiled ahead of time; returns (outputs, compile_s, run_s).

    The executable is kept per (``name``, ``fast``, argument shapes), so a second call with
    equal shapes does not recompile and ``compile_s`` is 0. ``name`` must identify ``fn``
    including what it closes over (e.g. a config).
    """
    args = jax.tree.map(jnp.asarray, args)
    spec = (name, fast, jax.tree.structure(args), tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(args)))
    compile_s = 0.0
    if spec not in _COMPILED:
        t0 = time.perf_counter()
        exe = jax.jit(fn, compiler_options=FAST_COMPILE if fast else None).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        _COMPILED[spec] = (exe, compile_s)
    exe, _ = _COMPILED[spec]
    t0 = time.perf_counter()
    out = jax.block_until_ready(exe(*args))
    return out, compile_s, time.perf_counter() - t0


def best_of(fn: Callable, *args, repeats: int = 5) -> Tuple[float, float]:
    """Best (wall, process CPU) seconds of ``repeats`` calls of ``fn(*args)`` after one warm-up
    call (which also compiles a jitted ``fn``).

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


def interleaved(calls: Mapping[str, Callable[[int], Any]], rounds: int) -> Dict[str, List[Tuple[float, float]]]:
    """(wall, process CPU) seconds of every call of each ``name -> call`` in ``calls``, over
    ``rounds`` rounds that call each once in turn (``call(r)`` in round ``r``, e.g. to draw a
    fresh key). Each call is waited for, its host callbacks included (``jax.effects_barrier``);
    nothing is warmed up here: compile and warm the calls first."""
    times: Dict[str, List[Tuple[float, float]]] = {name: [] for name in calls}
    for r in range(rounds):
        for name, call in calls.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(call(r))
            jax.effects_barrier()
            times[name].append((time.perf_counter() - t0, time.process_time() - c0))
    return times


def interleaved_best(fns: Mapping[str, tuple], *, rounds: int, repeats: int) -> Dict[str, Tuple[float, float]]:
    """Best (wall, CPU) seconds of each ``name -> (fn, args)`` over ``rounds`` rounds that take
    the functions in turn, :func:`best_of` ``repeats`` calls each (after its warm-up call); the
    best wall and the best CPU time are each the minimum over all rounds."""
    best = {k: (float("inf"), float("inf")) for k in fns}
    for _ in range(rounds):
        for k, (fn, args) in fns.items():
            w, c = best_of(fn, *args, repeats=repeats)
            best[k] = (min(best[k][0], w), min(best[k][1], c))
    return best
