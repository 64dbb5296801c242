"""The geometry-baseline suite: every baseline on a batch of worlds, scored on each true world
and on its empirical model (the experiments' tables and figures use it).
"""

from __future__ import annotations

import dataclasses
from typing import Dict, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.baselines.common import bound_of, feasible_positions
from dpdjax.baselines.evolution import optimize_ga, optimize_pso
from dpdjax.baselines.gradient import optimize_geometry
from dpdjax.baselines.static import circle_geometry
from dpdjax.physics import World
from dpdjax.timing import timed

SUITE_SEED = 31  # optimiser keys of the suite: fold_in(PRNGKey(31), b) for world b

METHODS = ("gradient (true world, oracle)", "gradient (empirical)", "GA (empirical)", "PSO (empirical)",
           "circle rule", "random placement")


@dataclasses.dataclass(frozen=True)
class SuiteBudget:
    """Budgets of the geometry baselines.

    Attributes:
      n_starts, steps: random starts and Adam steps of ``optimize_geometry``.
      population, generations: GA / PSO (evosax) sizes.
      n_random: random placements per world for the random baseline.
    """

    n_starts: int = 64
    steps: int = 400
    population: int = 128
    generations: int = 300
    n_random: int = 256


class SuiteResult(NamedTuple):
    """One baseline over a batch of B worlds.

    stations: [B, L, 2] m (random placement: [B, S, L, 2], S samples per world);
    bound_true, bound_empirical: [B] m ([B, S]); in_low_snr: [B, L] bool ([B, S, L]);
    compile_s, run_s: wall times of the whole batch.
    """

    stations: np.ndarray
    bound_true: np.ndarray
    bound_empirical: np.ndarray
    in_low_snr: np.ndarray
    compile_s: float
    run_s: float


def run_suite(worlds: World, n_stations: int, budget: SuiteBudget = SuiteBudget(),
              methods: Sequence[str] = METHODS, *, fast_compile: bool = False,
              objective: str = "mean") -> Dict[str, SuiteResult]:
    """Run the baselines on each of B worlds ([B] batched), keys fold_in(SUITE_SEED, b); the
    circle rule's ring phase is 2 pi b / (B L) (its orientation spread over the L-fold
    symmetric range). Scored on each true world and its empirical model. Worlds with several
    emitters: every method minimises and is scored by ``objective``
    (:func:`dpdjax.baselines.common.geometry_bound`)."""
    L, b = n_stations, budget
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; choose from {list(METHODS)}")
    B = jax.tree.leaves(worlds)[0].shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(SUITE_SEED), i))(jnp.arange(B))
    phases = 2 * jnp.pi * jnp.arange(B) / (B * L)
    fns = {
        "gradient (true world, oracle)": lambda w, k, ph: optimize_geometry(
            w, k, n_stations=L, n_starts=b.n_starts, steps=b.steps, objective=objective).stations,
        "gradient (empirical)": lambda w, k, ph: optimize_geometry(
            w.empirical(), k, n_stations=L, n_starts=b.n_starts, steps=b.steps, objective=objective).stations,
        "GA (empirical)": lambda w, k, ph: optimize_ga(
            w.empirical(), k, n_stations=L, population=b.population, generations=b.generations,
            objective=objective).stations,
        "PSO (empirical)": lambda w, k, ph: optimize_pso(
            w.empirical(), k, n_stations=L, population=b.population, generations=b.generations,
            objective=objective).stations,
        "circle rule": lambda w, k, ph: circle_geometry(w, n_stations=L, phase=ph, objective=objective).stations,
        "random placement": lambda w, k, ph: feasible_positions(k, w, (b.n_random, L)),
    }
    out = {}
    for name in methods:
        def score(w, k, ph, fn=fns[name]):
            st = fn(w, k, ph)
            return st, bound_of(w, st, objective), bound_of(w.empirical(), st, objective), w.in_low_snr(st)
        (st, bt, be, low), c_s, r_s = timed(("suite", name, L, b, objective), jax.vmap(score), (worlds, keys, phases),
                                            fast=fast_compile)
        out[name] = SuiteResult(*map(np.asarray, (st, bt, be, low)), compile_s=c_s, run_s=r_s)
    return out
