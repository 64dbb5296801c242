"""The eq. 14 DPD estimator: exact on noise-free data, efficient (RMSE -> CRLB), invariant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.crlb import error_bound
from dpdjax.estimator import dpd_cost, dpd_statistic, estimate, grid_points, rmse, squared_errors
from dpdjax.physics import make_scenario, mean_signal, synthesize, unit_waveform

MAP = ((-5000.0, 5000.0), (-5000.0, 5000.0))


def test_noise_free_estimate_is_exact_anywhere_on_the_map(x64):
    key = jax.random.PRNGKey(0)
    est = jax.jit(lambda z, sc: estimate(z, sc, bounds=MAP))
    worst = 0.0
    for i in range(12):
        k1, k2, key = jax.random.split(key, 3)
        emitter = jax.random.uniform(k1, (2,), minval=-4900.0, maxval=4900.0)
        stations = jax.random.uniform(k2, (3 + i % 2, 2), minval=-5000.0, maxval=5000.0)
        sc = make_scenario(stations=stations, emitter=emitter, key=k2)
        p = est(mean_signal(sc), sc)
        worst = max(worst, float(jnp.linalg.norm(p - emitter)))
    assert worst < 0.01, worst


@pytest.mark.parametrize("snr_db", [0.0, 10.0])
def test_monte_carlo_rmse_approaches_crlb(x64, snr_db):
    """Eq. 28 RMSE over 400 realisations / sqrt(trace CRLB) in [0.9, 1.15]."""
    stations = jnp.array([[2500.0, 300.0], [-1200.0, 2200.0], [-900.0, -2600.0]])
    emitter = jnp.array([150.0, -80.0])
    sc = make_scenario(stations=stations, emitter=emitter, noise_var=jnp.full((3,), 10 ** (-snr_db / 10)),
                       gains=jnp.exp(1j * jnp.array([0.3, 1.9, -2.2])))
    bounds = ((-1850.0, 2150.0), (-2080.0, 1920.0))  # +-2 km around the emitter
    ratio = float(rmse(jax.random.PRNGKey(1), sc, 400, bounds=bounds) / error_bound(sc))
    assert 0.9 <= ratio <= 1.15, ratio


def test_estimate_and_cost_ignore_emitter_and_gains(x64):
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2500.0], [-1800.0, -1800.0]]),
                       emitter=jnp.array([300.0, 200.0]))
    z = synthesize(jax.random.PRNGKey(2), sc)
    pts, _ = grid_points(((-1000.0, 1000.0), (-1000.0, 1000.0)), 250.0)
    other = sc.replace(emitter=jnp.array([-4000.0, 4000.0]), gains=sc.gains * 7j)
    np.testing.assert_allclose(dpd_cost(z, sc, pts), dpd_cost(z, other, pts), rtol=1e-12)
    np.testing.assert_allclose(estimate(z, sc, bounds=MAP), estimate(z, other, bounds=MAP), atol=1e-9)


def test_permuting_stations_changes_nothing(x64):
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2500.0], [-1800.0, -1800.0]]),
                       emitter=jnp.array([300.0, 200.0]), noise_var=jnp.array([1.0, 2.0, 0.5]),
                       gains=jnp.array([1.0, 0.5j, -0.7]))
    z = synthesize(jax.random.PRNGKey(3), sc)
    perm = jnp.array([2, 0, 1])
    sc_p = sc.replace(stations=sc.stations[perm], array_angles=sc.array_angles[perm],
                      gains=sc.gains[perm], noise_var=sc.noise_var[perm])
    np.testing.assert_allclose(estimate(z[perm], sc_p, bounds=MAP), estimate(z, sc, bounds=MAP), atol=1e-6)
    np.testing.assert_allclose(error_bound(sc_p), error_bound(sc), rtol=1e-12)


def test_statistic_is_least_squares_gain_times_response(x64):
    """Noise-free u_l(j) = b_l gamma_l(j) exactly (corrected eq. 12)."""
    wf = unit_waveform(jax.random.PRNGKey(4)) * (1 + jnp.arange(32))[:, None]
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2500.0]]), emitter=jnp.zeros(2),
                       waveform=wf, gains=jnp.array([0.3 + 0.1j, -2.0j]))
    from dpdjax.physics import response
    u = dpd_statistic(mean_signal(sc), sc)
    np.testing.assert_allclose(u, sc.gains[:, None, None] * response(sc, sc.emitter), atol=1e-12)


def test_vmapped_estimates_match_loop():
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2500.0], [-1800.0, -1800.0]]),
                       emitter=jnp.array([300.0, 200.0]))
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    zs = jax.jit(jax.vmap(lambda k: synthesize(k, sc)))(keys)
    est = jax.jit(lambda z: estimate(z, sc, bounds=MAP))
    batched = jax.vmap(est)(zs)
    looped = jnp.stack([est(z) for z in zs])
    np.testing.assert_allclose(batched, looped, atol=1e-3)
    errs = squared_errors(jax.random.PRNGKey(5), sc, 4, bounds=MAP)
    assert errs.shape == (4,) and np.all(np.isfinite(errs))


def test_float32_estimate_is_accurate():
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2500.0], [-1800.0, -1800.0]]),
                       emitter=jnp.array([1234.0, -2345.0]))
    p = estimate(mean_signal(sc), sc, bounds=MAP)
    assert p.dtype == jnp.float32
    assert float(jnp.linalg.norm(p - sc.emitter)) < 0.05


def test_fft_delay_table_matches_the_direct_sum():
    """The FFT-tabulated eq. 14 (the grid-search default) agrees with the direct sum."""
    from dpdjax.estimator import cost_from_statistic
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2500.0], [-1800.0, -1800.0]]),
                       emitter=jnp.array([300.0, 200.0]), noise_var=jnp.array([1.0, 2.0, 0.5]))
    z = synthesize(jax.random.PRNGKey(6), sc)
    u = dpd_statistic(z, sc)
    pts, _ = grid_points(MAP, 150.0)
    direct = np.asarray(cost_from_statistic(u, sc, pts, method="direct"))
    fft = np.asarray(cost_from_statistic(u, sc, pts, method="fft"))
    assert np.max(np.abs(fft - direct)) <= 0.01 * direct.max()
    assert np.argmax(fft) == np.argmax(direct)
    np.testing.assert_allclose(estimate(z, sc, bounds=MAP, method="fft"), estimate(z, sc, bounds=MAP, method="direct"),
                               atol=1e-3)
    with pytest.raises(ValueError, match="^method"):
        cost_from_statistic(u, sc, pts, method="nope")
