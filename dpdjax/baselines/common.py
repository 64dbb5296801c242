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


def feasible_positions(key: Array, world: World, shape) -> Array:
    """Random feasible positions (inside the map, outside the forbidden disc).  shape + [2] m.

    Draws uniformly in the map and pushes points inside the disc radially onto its edge
    (rejection-free), so the distribution is *not* uniform over the feasible set: the disc's
    edge carries the disc's share of the mass (pi R^2 / extent^2, 3% on the default map).
    Used for random starts and random placements.
    """
    h = world.half_extent
    pts = jax.random.uniform(key, tuple(shape) + (2,), minval=-h, maxval=h)
    return world.project(pts)
