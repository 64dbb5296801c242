"""Static geometries: the empirical rule of thumb and random placements."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dpdjax.baselines.common import GeometryResult, bound_of, feasible_positions
from dpdjax.physics import World

Array = jax.Array


def circle_geometry(world: World, *, n_stations: int, radius: float | None = None,
                    phase: float = 0.0) -> GeometryResult:
    """The rule of thumb: stations evenly spaced on a circle around the emitter.

    ``radius`` defaults to just outside the forbidden disc (the free-space optimum radius,
    see :func:`dpdjax.baselines.gradient.analytic_optimum_bound`); ``phase`` rotates the ring, rad.
    """
    r = world.forbidden_radius * 1.001 if radius is None else radius
    ang = phase + 2 * jnp.pi * jnp.arange(n_stations) / n_stations
    st = world.project(world.emitter + r * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1))
    b = bound_of(world, st)
    return GeometryResult(stations=st, bound=b, history=b[None])


def random_geometry(world: World, key: Array, *, n_stations: int, n_samples: int = 1) -> GeometryResult:
    """Uniform random feasible placements: the mean bound over ``n_samples`` and the first one."""
    st = feasible_positions(key, world, (n_samples, n_stations))
    b = bound_of(world, st)
    return GeometryResult(stations=st[0], bound=jnp.mean(b), history=b)
