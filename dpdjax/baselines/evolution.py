"""GA and PSO geometry search (evosax), the paper's comparison methods.

As in the paper, they optimise on the *empirical* model (free-space, ``world.empirical()``),
blind to the low-SNR regions, and are then scored on the true world. Candidates are made
feasible by the same projection the environment uses before they are evaluated.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from evosax.algorithms import PSO, SimpleGA

from dpdjax.baselines.common import GeometryResult, bound_of, feasible_positions
from dpdjax.physics import World

Array = jax.Array


def _evolve(algo_cls, world: World, key: Array, n_stations: int, population: int, generations: int,
            algo_kwargs: dict, param_updates: dict, objective: str = "mean") -> GeometryResult:
    scale = 1000.0  # search in km
    dummy = jnp.zeros((n_stations, 2))
    algo = algo_cls(population_size=population, solution=dummy, **algo_kwargs)
    params = algo.default_params.replace(**param_updates)

    def fitness(pop):
        st = jax.vmap(lambda x: world.project(x * scale))(pop)
        return jnp.log(bound_of(world, st, objective)), st

    k_init, k_pop, k_loop = jax.random.split(key, 3)
    pop0 = feasible_positions(k_pop, world, (population, n_stations)) / scale
    fit0, _ = fitness(pop0)
    state = algo.init(k_init, pop0, fit0, params)

    def gen(state, k):
        k_ask, k_tell = jax.random.split(k)
        pop, state = algo.ask(k_ask, state, params)
        fit, _ = fitness(pop)
        state, _ = algo.tell(k_tell, pop, fit, state, params)
        return state, jnp.exp(state.best_fitness)

    state, hist = jax.lax.scan(gen, state, jax.random.split(k_loop, generations))
    best = world.project(state.best_solution.reshape(n_stations, 2) * scale)
    return GeometryResult(stations=best, bound=bound_of(world, best, objective), history=hist)


@functools.partial(jax.jit, static_argnames=("n_stations", "population", "generations", "objective"))
def optimize_ga(world: World, key: Array, *, n_stations: int, population: int = 128,
                generations: int = 300, objective: str = "mean") -> GeometryResult:
    """Genetic algorithm (evosax SimpleGA: truncation selection, Gaussian mutation with a
    decaying std from 0.5 km, uniform crossover 0.5) minimising log error_bound on ``world``
    (several emitters: the ``objective`` of :func:`dpdjax.baselines.common.geometry_bound`)."""
    sched = optax.exponential_decay(0.5, generations, 0.02)
    return _evolve(SimpleGA, world, key, n_stations, population, generations,
                   dict(std_schedule=sched), dict(crossover_rate=0.5), objective)


@functools.partial(jax.jit, static_argnames=("n_stations", "population", "generations", "objective"))
def optimize_pso(world: World, key: Array, *, n_stations: int, population: int = 128,
                 generations: int = 300, objective: str = "mean") -> GeometryResult:
    """Particle swarm optimisation (evosax PSO, default inertia 0.75, c1 1.5, c2 2.0)
    minimising log error_bound on ``world`` (several emitters: as :func:`optimize_ga`)."""
    return _evolve(PSO, world, key, n_stations, population, generations, {}, {}, objective)
