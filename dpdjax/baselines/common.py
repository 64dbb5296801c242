"""Shared pieces of the geometry baselines: the result type and the scored objective."""

from __future__ import annotations

from typing import NamedTuple

import jax

from dpdjax.crlb import error_bound
from dpdjax.physics import World

Array = jax.Array


class GeometryResult(NamedTuple):
    """A geometry and its error bound on the world it was optimised on.

    Attributes:
      stations: [L, 2] m, the best geometry found.
      bound: [] m, sqrt(trace CRLB) of ``stations`` on the optimisation world.
      history: [steps] m, best bound so far per iteration (for convergence plots).
    """

    stations: Array
    bound: Array
    history: Array


def bound_of(world: World, stations: Array) -> Array:
    """Error bound of a geometry [..., L, 2] on ``world``.  -> [...] m."""
    flat = stations.reshape((-1,) + stations.shape[-2:])
    b = jax.vmap(lambda st: error_bound(world.scenario(st)))(flat)
    return b.reshape(stations.shape[:-2])


def feasible_uniform(key: Array, world: World, shape) -> Array:
    """Uniform random feasible positions (inside the map, outside the disc).  shape + [2] m.

    Rejection-free: draws in the map and pushes disc points out radially (slightly denser
    near the disc, irrelevant for random starts).
    """
    h = world.half_extent
    pts = jax.random.uniform(key, tuple(shape) + (2,), minval=-h, maxval=h)
    return world.project(pts)
