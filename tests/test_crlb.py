"""The CRLB three ways (eq. 15, Slepian–Bangs autodiff, closed form), gradients, invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_scene
from dpdjax.crlb import crlb, crlb_closed_form, crlb_fim, error_bound, fisher_information
from dpdjax.physics import World, make_scenario


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def test_eq15_matches_slepian_bangs_and_closed_form(x64):
    keys = jax.random.split(jax.random.PRNGKey(20), 7)  # 7 distinct (L, M), each a compile
    worst_eq15, worst_closed = 0.0, 0.0
    seen = set()
    three_ways = jax.jit(lambda sc: (crlb_fim(sc), crlb(sc), crlb_closed_form(sc)))  # one compile per shape
    for k in keys:
        sc = random_scene(k)
        seen.add((sc.n_stations, sc.n_elements))
        ref, eq15, closed = three_ways(sc)
        assert ref.dtype == jnp.float64
        worst_eq15 = max(worst_eq15, rel(eq15, ref))
        worst_closed = max(worst_closed, rel(closed, ref))
    assert len(seen) > 5  # the sweep really covers several (L, M)
    assert worst_eq15 <= 1e-6, worst_eq15
    assert worst_closed <= 1e-6, worst_closed


def test_bound_is_sqrt_trace(x64):
    sc = random_scene(jax.random.PRNGKey(3))
    np.testing.assert_allclose(error_bound(sc), np.sqrt(np.trace(crlb_fim(sc))), rtol=1e-9)


def test_single_station_range_only_term(x64):
    """Endfire ULA (no bearing information): F = eta M B2 / c^2 e e^T exactly."""
    J, K, M = 8, 4, 3
    sc = make_scenario(stations=jnp.array([[0.0, 0.0]]), emitter=jnp.array([3000.0, 0.0]),
                       array_angles=jnp.array([0.0]), waveform=jnp.ones((J, K), jnp.complex128),
                       freqs=(jnp.arange(J) - 3.5) * 20e3, gains=jnp.array([2.0 + 0j]),
                       noise_var=jnp.array([0.5]), n_elements=M)
    f = fisher_information(sc)
    eta = 2 * 4.0 * J * K / 0.5
    w = 2 * np.pi * (np.arange(J) - 3.5) * 20e3
    expected = eta * M * np.mean(w ** 2) / 299_792_458.0 ** 2
    np.testing.assert_allclose(f[0, 0], expected, rtol=1e-12)
    assert abs(float(f[1, 1])) < 1e-12 * expected
    assert np.isinf(error_bound(sc))  # one endfire station cannot fix a position


def test_grad_matches_finite_differences(x64):
    world = World.default()
    stations = jnp.array([[2100.0, 300.0], [-900.0, 1800.0], [-400.0, -2500.0], [3000.0, -3000.0]])

    f = jax.jit(lambda st: error_bound(world.scenario(st)))

    g = jax.grad(f)(stations)
    h = 1e-2
    fd = np.zeros_like(np.asarray(stations))
    for i in range(stations.shape[0]):
        for c in range(2):
            e = jnp.zeros_like(stations).at[i, c].set(h)
            fd[i, c] = (f(stations + e) - f(stations - e)) / (2 * h)
    assert rel(g, fd) <= 1e-5, (g, fd)

    # Also on a plain scene (fixed gains and noise): geometry alone.
    sc = random_scene(jax.random.PRNGKey(5), L=3)
    f2 = jax.jit(lambda st: error_bound(sc.replace(stations=st)))
    g2 = jax.grad(f2)(sc.stations)
    fd2 = np.zeros(sc.stations.shape)
    for i in range(3):
        for c in range(2):
            e = jnp.zeros_like(sc.stations).at[i, c].set(h)
            fd2[i, c] = (f2(sc.stations + e) - f2(sc.stations - e)) / (2 * h)
    assert rel(g2, fd2) <= 1e-5


def _rotate(sc, angle, shift):
    c, s = np.cos(angle), np.sin(angle)
    rot = jnp.array([[c, -s], [s, c]])
    return sc.replace(stations=sc.stations @ rot.T + shift, emitter=rot @ sc.emitter + shift,
                      array_angles=sc.array_angles + angle)


@pytest.mark.parametrize("fn", [error_bound, lambda sc: jnp.sqrt(jnp.trace(crlb(sc)))])
def test_invariances(x64, fn):
    for seed in range(4):
        sc = random_scene(jax.random.PRNGKey(100 + seed))
        b0 = fn(sc)
        np.testing.assert_allclose(fn(_rotate(sc, 0.7, jnp.array([1234.0, -321.0]))), b0, rtol=1e-9)
        np.testing.assert_allclose(fn(_rotate(sc, -2.1, jnp.array([0.0, 0.0]))), b0, rtol=1e-9)
        perm = np.random.default_rng(seed).permutation(sc.n_stations)
        sc_p = sc.replace(stations=sc.stations[perm], array_angles=sc.array_angles[perm],
                          gains=sc.gains[perm], noise_var=sc.noise_var[perm])
        np.testing.assert_allclose(fn(sc_p), b0, rtol=1e-9)
        np.testing.assert_allclose(fn(sc.replace(freqs=sc.freqs + 5e5)), b0, rtol=1e-8)


def test_float32_matches_float64_on_default_world():
    key = jax.random.PRNGKey(7)
    stations64 = []
    with jax.enable_x64(True):
        world64 = World.default()
        pts = jax.random.uniform(key, (64, 3, 2), minval=-5000.0, maxval=5000.0, dtype=jnp.float64)
        pts = world64.project(pts)
        b64 = np.asarray(jax.jit(jax.vmap(lambda st: error_bound(world64.scenario(st))))(pts))
        stations64 = np.asarray(pts)
    world32 = World.default()
    b32 = np.asarray(jax.jit(jax.vmap(lambda st: error_bound(world32.scenario(st))))(jnp.asarray(stations64, jnp.float32)))
    assert b32.dtype == np.float32
    assert np.all(np.isfinite(b64))
    assert np.max(np.abs(b32 / b64 - 1)) <= 1e-3


def test_degenerate_geometries_are_never_nan():
    world = World.default()
    cases = {
        "station on emitter": jnp.array([[0.0, 0.0], [2000.0, 0.0], [0.0, 2000.0]]),
        "coincident stations": jnp.array([[2000.0, 0.0], [2000.0, 0.0], [0.0, 2000.0]]),
        "all coincident": jnp.array([[2000.0, 0.0], [2000.0, 0.0], [2000.0, 0.0]]),
    }
    bound_fn = jax.jit(lambda s: error_bound(world.scenario(s)))
    grad_fn = jax.jit(jax.grad(lambda s: error_bound(world.scenario(s))))
    for name, st in cases.items():
        b = bound_fn(st)
        g = grad_fn(st)
        assert not np.isnan(b), name
        assert np.all(np.isfinite(g)), name
    # A singular information matrix: two collinear endfire stations -> +inf bound, zero gradient.
    sc = make_scenario(stations=jnp.array([[1000.0, 0.0], [3000.0, 0.0]]), emitter=jnp.zeros(2),
                       array_angles=jnp.array([0.0, 0.0]))
    assert np.isinf(error_bound(sc))
    g = jax.grad(lambda s: error_bound(sc.replace(stations=s)))(sc.stations)
    assert np.all(np.isfinite(g))
    for fn in (crlb, crlb_fim, crlb_closed_form):
        assert not np.any(np.isnan(fn(world.scenario(cases["coincident stations"])))), fn


def test_vmap_over_geometries_matches_loop():
    world = World.default()
    pts = world.project(jax.random.uniform(jax.random.PRNGKey(0), (16, 3, 2), minval=-5e3, maxval=5e3))
    batched = jax.jit(jax.vmap(lambda st: error_bound(world.scenario(st))))(pts)
    looped = np.array([error_bound(world.scenario(p)) for p in pts])
    np.testing.assert_allclose(batched, looped, rtol=1e-5)


def _worlds64():
    """Worlds that exercise every field of ``error_bounds``: the default map, a random map with a
    random emitter, a user's noise grid, several emitters (the first one counts), free space and
    other array sizes."""
    grid = jax.random.uniform(jax.random.PRNGKey(5), (9, 7), jnp.float64, 0.0, 12.0)
    return {
        "default": World.default(),
        "random map, random emitter": World.random(jax.random.PRNGKey(3), random_emitter=True),
        "noise grid": World.default().replace(noise_grid=grid),
        "two emitters": World.default(n_emitters=2),
        "free space, M = 6": World.create(n_elements=6).empirical(),
    }


@pytest.mark.parametrize("n_stations", [3, 5])
def test_error_bounds_batch_equals_the_per_scenario_path(x64, n_stations):
    """``error_bounds(world, s)`` is ``error_bound(world.scenario(s))`` per geometry, bound and
    gradient, to float64 rounding, with the degenerate geometries' +inf and zero gradient."""
    from dpdjax.crlb import error_bounds
    for name, world in _worlds64().items():
        pts = jax.random.uniform(jax.random.PRNGKey(n_stations), (64, n_stations, 2), jnp.float64, -5e3, 5e3)
        pts = world.project(pts)
        # a station on the emitter (a singular geometry) and one at the map centre (axis rule's guard)
        pts = pts.at[0, 0].set(world.emitter).at[1, 1].set(jnp.zeros(2))
        per = lambda s: error_bound(world.scenario(s))
        # each side one jitted program per world (op by op, the per-scenario gradient took minutes)
        ref, got = jax.jit(jax.vmap(per))(pts), error_bounds(world, pts)
        assert got.shape == (64,) and got.dtype == jnp.float64, name
        np.testing.assert_array_equal(np.isinf(got), np.isinf(ref), err_msg=name)
        fin = np.isfinite(np.asarray(ref))
        assert fin.sum() >= 60, name
        np.testing.assert_allclose(np.asarray(got)[fin], np.asarray(ref)[fin], rtol=1e-10, err_msg=name)
        g_ref = jax.jit(jax.vmap(jax.grad(per)))(pts)
        g_got = jax.jit(jax.grad(lambda s: error_bounds(world, s).sum()))(pts)
        assert np.all(np.isfinite(g_got)), name
        np.testing.assert_allclose(g_got, g_ref, rtol=1e-8, atol=1e-14, err_msg=name)
        # leading axes are kept
        assert error_bounds(world, pts.reshape(4, 16, n_stations, 2)).shape == (4, 16)
        assert error_bounds(world, pts[2]).shape == ()


def test_broadside_axes_are_the_angles_as_vectors(x64):
    from dpdjax.physics import broadside_angles, broadside_axes_xy
    pts = jnp.concatenate([jnp.zeros((1, 2)), jax.random.normal(jax.random.PRNGKey(0), (32, 2)) * 3e3])
    angles = broadside_angles(pts, jnp.zeros(2))
    ax, ay = broadside_axes_xy(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(ax, jnp.cos(angles), atol=1e-12)
    np.testing.assert_allclose(ay, jnp.sin(angles), atol=1e-12)
    np.testing.assert_allclose(ax ** 2 + ay ** 2, 1.0, rtol=1e-12)
