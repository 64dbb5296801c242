"""Optimal free-space geometries per location system (issue 18 item 5): the analytic optima
(Bishop, Fidan, Anderson, Dogancay and Pathirana, "Optimality analysis of sensor-target
localization geometries", Automatica 46 (2010) 479-492, for bearings and ranges; the unknown-t0
condition from this project's Schur complement, docs/design.md section 4c) satisfy their
conditions, and ``optimize_geometry(..., system=...)`` reaches them within 1%."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax import systems
from dpdjax.baselines import analytic_optimum_bound, optimize_geometry
from dpdjax.physics import World

L = 3


def ring(world, degrees):
    th = np.deg2rad(np.asarray(degrees, float))
    return world.emitter + world.forbidden_radius * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)


def bound(world, stations, system):
    return float(systems.error_bound(world.scenario(stations), system))


def test_analytic_optima_satisfy_their_conditions():
    world = World.free_space()
    even = ring(world, [0.0, 120.0, 240.0])
    half = ring(world, [0.0, 60.0, 120.0])  # sum exp(2i theta) = 0 but sum e != 0
    th = np.deg2rad([0.0, 120.0, 240.0])
    assert abs(np.exp(2j * th).sum()) < 1e-12 and abs(np.exp(1j * th).sum()) < 1e-12
    for system in systems.SYSTEMS:
        b_star = float(analytic_optimum_bound(world, L, system))
        np.testing.assert_allclose(bound(world, even, system), b_star, rtol=1e-6)
        # A local minimum: moving one station along or off the ring increases the bound.
        for d in ([0.0, 30.0], [50.0, 0.0], [0.0, -30.0]):
            assert bound(world, even.at[0].add(jnp.asarray(d)), system) > b_star, (system, d)
        if system == "dpd_unknown_t0":  # the Schur term: the dpd optimum at 0/60/120 deg is not optimal here
            assert bound(world, half, system) > 1.05 * b_star
        else:  # bearings and ranges: only sum exp(2i theta) = 0 matters (non-unique optimum)
            np.testing.assert_allclose(bound(world, half, system), b_star, rtol=1e-6)
    # Less knowledge, larger optimum; t0 costs nothing at its optimum.
    b = {s: float(analytic_optimum_bound(world, L, s)) for s in systems.SYSTEMS}
    assert b["dpd"] == b["dpd_unknown_t0"] < b["aoa"]
    with pytest.raises(ValueError, match="^n_stations"):
        analytic_optimum_bound(world, 2, "dpd_unknown_t0")
    with pytest.raises(ValueError, match="^system"):
        optimize_geometry(world, jax.random.PRNGKey(0), n_stations=3, system="tdoa")


@pytest.mark.parametrize("system", systems.SYSTEMS)
def test_optimize_geometry_reaches_each_systems_analytic_optimum(system):
    world = World.free_space()
    res = optimize_geometry(world, jax.random.PRNGKey(0), n_stations=L, n_starts=16, steps=300, system=system)
    opt = float(analytic_optimum_bound(world, L, system))
    b = float(res.bound)
    print(f"{system}: optimised {b:.5f} m, analytic {opt:.5f} m, ratio {b / opt:.6f}")
    assert opt * (1 - 1e-4) <= b <= opt * 1.01, (system, b, opt)
    np.testing.assert_allclose(b, bound(world, res.stations, system), rtol=1e-6)
    r = np.linalg.norm(np.asarray(res.stations - world.emitter), axis=-1)
    np.testing.assert_allclose(r, world.forbidden_radius, rtol=1e-3)
    ang = np.arctan2(*np.asarray(res.stations - world.emitter).T[::-1])
    assert abs(np.exp(2j * ang).sum()) < 0.05, (system, np.rad2deg(ang))  # balanced angles
    if system == "dpd_unknown_t0":
        assert abs(np.exp(1j * ang).sum()) < 0.05, np.rad2deg(ang)  # sum e_l = 0 as well

