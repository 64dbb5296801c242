"""Shared pieces of the geometry baselines: the result type and the scored objective."""

from __future__ import annotations

from typing import NamedTuple

import jax

import dpdjax.systems as systems
from dpdjax.crlb import combine_bounds, error_bound, error_bounds, error_bounds_multi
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


def geometry_bound(world: World, stations: Array, *, system: str = "dpd", objective: str = "mean") -> Array:
    """The objective every geometry baseline minimises: the error bound of stations [L, 2] m on
    ``world``, m.  [].

    One emitter: ``system``'s bound (``dpdjax.crlb.error_bound`` for "dpd"). Several emitters
    (``world.n_emitters`` > 1, "dpd" only): their bounds combined by ``objective``, "mean"
    (geometric mean) or "worst" (:func:`dpdjax.crlb.combine_bounds`), as the environment's
    ``emitter_reward`` does."""
    if world.n_emitters > 1:
        if system != "dpd":
            raise ValueError(f"system: several emitters need 'dpd', got {system!r}")
        return combine_bounds(error_bounds_multi(world.multi_scenario(stations)), objective)
    if system == "dpd":
        return error_bound(world.scenario(stations))
    return systems.error_bound(world.scenario(stations), system)


def bound_of(world: World, stations: Array, objective: str = "mean") -> Array:
    """Error bound of a geometry [..., L, 2] on ``world`` (:func:`geometry_bound`, "dpd").  -> [...] m.

    One emitter: :func:`dpdjax.crlb.error_bounds`, the whole batch with the geometries minor (the
    same values as :func:`geometry_bound` per geometry, faster for a population or a batch).
    Several emitters: :func:`geometry_bound` vmapped over the geometries."""
    if world.n_emitters == 1:
        return error_bounds(world, stations)
    flat = stations.reshape((-1,) + stations.shape[-2:])
    b = jax.vmap(lambda st: geometry_bound(world, st, objective=objective))(flat)
    return b.reshape(stations.shape[:-2])


def emitter_bounds_of(world: World, stations: Array) -> Array:
    """Each emitter's error bound for a geometry [..., L, 2] on ``world``.  -> [..., H] m."""
    flat = stations.reshape((-1,) + stations.shape[-2:])
    b = jax.vmap(lambda st: error_bounds_multi(world.multi_scenario(st)))(flat)
    return b.reshape(stations.shape[:-2] + (world.n_emitters,))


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
