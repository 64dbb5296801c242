"""Static geometries: the empirical rule of thumb and random placements."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dpdjax.baselines.common import GeometryResult, bound_of, feasible_positions
from dpdjax.physics import World

Array = jax.Array


def circle_geometry(world: World, *, n_stations: int, radius: float | None = None,
                    phase: float = 0.0, objective: str = "mean") -> GeometryResult:
    """The rule of thumb: stations evenly spaced on a circle around the emitter.

    ``radius`` defaults to just outside the forbidden disc (the free-space optimum radius,
    see :func:`dpdjax.baselines.gradient.analytic_optimum_bound`); ``phase`` rotates the ring, rad.
    Several emitters: the circle is centred on their centroid and by default passes just
    outside the farthest forbidden disc (radius = largest centroid-emitter distance +
    forbidden radius), enclosing them all; the bound is ``objective``'s
    (:func:`dpdjax.baselines.common.geometry_bound`).
    """
    centre, r0 = world.emitter, world.forbidden_radius * 1.001
    if world.n_emitters > 1:
        centre = jnp.mean(world.emitters, axis=0)
        r0 = jnp.max(jnp.linalg.norm(world.emitters - centre, axis=-1)) + r0
    r = r0 if radius is None else radius
    ang = phase + 2 * jnp.pi * jnp.arange(n_stations) / n_stations
    st = world.project(centre + r * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1))
    b = bound_of(world, st, objective)
    return GeometryResult(stations=st, bound=b, history=b[None])


def random_geometry(world: World, key: Array, *, n_stations: int, n_samples: int = 1) -> GeometryResult:
    """Uniform random feasible placements: the mean bound over ``n_samples`` and the first one."""
    st = feasible_positions(key, world, (n_samples, n_stations))
    b = bound_of(world, st)
    return GeometryResult(stations=st[0], bound=jnp.mean(b), history=b)
