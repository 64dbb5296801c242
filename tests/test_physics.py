"""Signal model and world: conventions, statistics, the map, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.physics import (SPEED_OF_LIGHT, World, element_offsets, make_scenario, mean_signal,
                            response, synthesize, wavenumber)


def test_steering_convention_broadside_and_endfire(x64):
    st = jnp.array([[0.0, 0.0], [0.0, 0.0]])
    sc = make_scenario(stations=st, emitter=jnp.array([0.0, 3000.0]), array_angles=jnp.array([0.0, jnp.pi / 2]),
                       n_elements=4)
    g = response(sc, sc.emitter)  # [L, J, M]
    # Station 0: axis +x, emitter along +y -> broadside, equal phase on all elements.
    np.testing.assert_allclose(g[0] / g[0][:, :1], 1.0, atol=1e-12)
    # Station 1: axis +y, emitter along +y -> endfire, phase steps kappa * lambda/2 = pi.
    d = element_offsets(4, sc.carrier_hz)
    np.testing.assert_allclose(g[1, 0], np.exp(-1j * 2 * np.pi * sc.freqs[0] * 3000 / SPEED_OF_LIGHT)
                               * np.exp(1j * wavenumber(sc.carrier_hz) * d), atol=1e-9)
    assert np.allclose(np.diff(d), SPEED_OF_LIGHT / sc.carrier_hz / 2)
    assert abs(d.sum()) < 1e-12  # centred ULA


def test_synthesized_noise_has_the_model_statistics(x64):
    sc = make_scenario(stations=jnp.array([[1000.0, 0.0], [0.0, 1000.0]]), emitter=jnp.zeros(2),
                       noise_var=jnp.array([0.5, 2.0]))
    zs = jax.jit(jax.vmap(lambda k: synthesize(k, sc)))(jax.random.split(jax.random.PRNGKey(0), 64))
    n = zs - mean_signal(sc)
    var = np.mean(np.abs(n) ** 2, axis=(0, 2, 3, 4))
    np.testing.assert_allclose(var, [0.5, 2.0], rtol=0.05)
    assert abs(np.mean(n ** 2)) < 0.02  # circular: E[n n^T] = 0


def test_default_world_snr_and_path_loss(x64):
    w = World.default()
    assert w.extent == 10_000.0 and w.forbidden_radius == 1_000.0
    np.testing.assert_allclose(w.emitter, [0.0, 0.0])
    clear = jnp.array([[0.0, -4900.0]])
    assert float(w.noise_db(clear)[0]) < 0.5
    # Path loss: amplitude ~ 1/d (free space lambda / (4 pi d)).
    p = jnp.array([[1000.0, 0.0], [2000.0, 0.0]])
    b = np.abs(w.empirical().gains(p))
    np.testing.assert_allclose(b[0] / b[1], 2.0, rtol=1e-12)
    np.testing.assert_allclose(20 * np.log10(b[0]), w.snr_db, atol=1e-9)  # noise floor 1


def test_default_regions_cut_the_ring_outside_the_forbidden_disc():
    w = World.default()
    theta = jnp.linspace(-jnp.pi, jnp.pi, 720, endpoint=False)
    ring = 1100.0 * jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
    low = np.asarray(w.in_low_snr(ring))
    frac = low.mean()
    assert 0.2 < frac < 0.6, frac  # regions cut the ring, but leave gaps
    # at least three separate blocked arcs
    edges = np.sum(low != np.roll(low, 1))
    assert edges >= 6
    assert not np.any(np.asarray(w.empirical().in_low_snr(ring)))


def test_random_worlds_vmap_and_differ():
    worlds = jax.jit(jax.vmap(lambda k: World.random(k)))(jax.random.split(jax.random.PRNGKey(0), 8))
    assert worlds.region_centres.shape == (8, 8, 2)
    pts = jnp.array([[1500.0, 0.0], [0.0, -2000.0]])
    f = jax.jit(jax.vmap(lambda w: w.noise_db(pts)))(worlds)
    assert f.shape == (8, 2)
    assert np.std(np.asarray(f)) > 0.1
    r = np.linalg.norm(np.asarray(worlds.region_centres), axis=-1)
    assert np.all(r >= 1200.0 - 1e-3)


def test_project_makes_points_feasible():
    w = World.default()
    pts = jax.random.uniform(jax.random.PRNGKey(1), (500, 2), minval=-8000.0, maxval=8000.0)
    pts = jnp.concatenate([pts, jnp.zeros((1, 2))])
    q = w.project(pts)
    assert np.all(np.asarray(w.feasible(q)))
    keep = np.asarray(w.feasible(pts))
    np.testing.assert_allclose(np.asarray(q)[keep], np.asarray(pts)[keep])


@pytest.mark.parametrize("kwargs, field", [
    (dict(extent=-1.0), "extent"),
    (dict(forbidden_radius=6000.0), "forbidden_radius"),
    (dict(n_bins=0), "n_bins"),
    (dict(n_snapshots=0), "n_snapshots"),
    (dict(n_elements=0), "n_elements"),
    (dict(snr_db=float("nan")), "snr_db"),
    (dict(emitter=(9000.0, 0.0)), "emitter"),
    (dict(regions=[(0, 0, -1, 1, 0, 10)]), "regions"),
])
def test_world_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        World.create(**kwargs)


@pytest.mark.parametrize("kwargs, field", [
    (dict(stations=jnp.zeros((3, 3))), "stations"),
    (dict(noise_var=jnp.array([1.0, -1.0])), "noise_var"),
    (dict(gains=jnp.ones(3)), "gains"),
    (dict(waveform=jnp.ones((5, 2))), "waveform"),
    (dict(n_elements=0), "n_elements"),
    (dict(emitter=jnp.array([jnp.nan, 0.0])), "emitter"),
])
def test_scenario_validation_names_the_field(kwargs, field):
    base = dict(stations=jnp.array([[1000.0, 0.0], [0.0, 1000.0]]), emitter=jnp.zeros(2))
    base.update(kwargs)
    with pytest.raises(ValueError, match=f"^{field}"):
        make_scenario(**base)


def test_noise_field_bumps_are_the_rotated_gaussians_written_out_or_batched(x64):
    """``World.noise_db_xy`` (the bumps' exponents as quadratic forms, ``region_quadratics``) is
    sum_r peak_r exp(-1/2 (p - c_r)^T Sigma_r^-1 (p - c_r)) with Sigma_r = R diag(s1^2, s2^2) R^T,
    computed here from the rotation matrices; the batched form used beyond UNROLLED_REGIONS
    regions gives the same field, and so do the gradients."""
    import dpdjax.physics as physics

    world = World.random(jax.random.PRNGKey(7), n_regions=6)
    pts = jax.random.uniform(jax.random.PRNGKey(8), (5, 40, 2), jnp.float64, -5e3, 5e3)
    expect = np.zeros(pts.shape[:-1])
    for c, s, a, p in zip(np.asarray(world.region_centres), np.asarray(world.region_scales),
                          np.asarray(world.region_angles), np.asarray(world.region_db)):
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        prec = rot @ np.diag(1.0 / s ** 2) @ rot.T
        d = np.asarray(pts) - c
        expect += p * np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, prec, d))
    np.testing.assert_allclose(world.noise_db(pts), expect, rtol=1e-12, atol=1e-12)
    regions = (world.region_centres, world.region_scales, world.region_angles, world.region_db)

    def f(regions, q):
        c, s, a, p = regions
        w = world.replace(region_centres=c, region_scales=s, region_angles=a, region_db=p)
        return jnp.sum(jnp.sin(w.noise_db(q)))

    unrolled, g_unrolled = f(regions, pts), jax.grad(f, argnums=(0, 1))(regions, pts)
    saved = physics.UNROLLED_REGIONS
    try:
        physics.UNROLLED_REGIONS = 0  # every region count takes the batched [R, ...] form
        batched, g_batched = f(regions, pts), jax.grad(f, argnums=(0, 1))(regions, pts)
    finally:
        physics.UNROLLED_REGIONS = saved
    np.testing.assert_allclose(batched, unrolled, rtol=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves(g_batched), jax.tree_util.tree_leaves(g_unrolled)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
