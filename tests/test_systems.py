"""Other location systems (dpdjax.systems, dpdjax.two_step): closed-form Fisher information against
autodiff Slepian-Bangs, NaN-free bounds, the unknown-t0 DPD estimator, two-step estimators on
noise-free data, and Monte-Carlo RMSE against each system's bound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_scene
from dpdjax import systems
from dpdjax.crlb import error_bound as dpd_error_bound
from dpdjax.crlb import fisher_information as dpd_fisher
from dpdjax.physics import make_scenario, response

MAP = ((-5000.0, 5000.0), (-5000.0, 5000.0))


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def test_closed_forms_match_autodiff_slepian_bangs(x64):
    """Each system's closed form equals jacfwd Slepian-Bangs with its nuisance Schur-complemented."""
    worst = {s: 0.0 for s in systems.SYSTEMS}
    worst_t0_term = 0.0
    for seed in range(5):
        sc = random_scene(jax.random.PRNGKey(40 + seed), J=int(4 + 3 * seed), K=1 + seed % 3)
        for s in systems.SYSTEMS:
            closed = systems.fisher_information(sc, s)
            ref = systems.slepian_bangs(sc, s, t0=1.7e-5 * seed)
            assert closed.dtype == jnp.float64
            worst[s] = max(worst[s], rel(closed, ref))
        # The t0 correction itself (F_dpd - F_t0) agrees, not only the sum dominated by F_dpd.
        corr = dpd_fisher(sc) - systems.fisher_information(sc, "dpd_unknown_t0")
        corr_ref = dpd_fisher(sc) - systems.slepian_bangs(sc, "dpd_unknown_t0")
        worst_t0_term = max(worst_t0_term, rel(corr, corr_ref))
        np.testing.assert_array_equal(systems.fisher_information(sc, "dpd"), dpd_fisher(sc))
        np.testing.assert_allclose(systems.error_bound(sc, "dpd"), dpd_error_bound(sc), rtol=1e-15)
    assert max(worst.values()) <= 1e-9, worst
    assert worst_t0_term <= 1e-9, worst_t0_term


def test_deterministic_aoa_bound_matches_autodiff_and_orders_the_systems(x64):
    sc = random_scene(jax.random.PRNGKey(7), L=3, M=3, J=4, K=2)
    assert rel(systems.aoa_fisher_deterministic(sc), systems.slepian_bangs_aoa_deterministic(sc)) <= 1e-9
    b = {s: float(systems.error_bound(sc, s)) for s in systems.SYSTEMS}
    # Less knowledge, larger bound: dpd <= unknown t0 <= (no timing at all) aoa.
    assert b["dpd"] <= b["dpd_unknown_t0"] <= b["aoa"], b
    bdet = float(jnp.sqrt(jnp.trace(jnp.linalg.inv(systems.aoa_fisher_deterministic(sc)))))
    assert bdet <= b["aoa"]


def test_unknown_t0_is_tdoa_information(x64):
    """Range part of F_t0 = beta-weighted covariance of the line-of-sight vectors; a t0 shift in the
    data changes nothing; one station alone has no range information left."""
    sc = random_scene(jax.random.PRNGKey(8), L=4)
    f_joint = systems.fisher_unknown_t0_joint(sc)
    assert np.all(np.linalg.eigvalsh(np.asarray(f_joint)) > 0)
    one = make_scenario(stations=jnp.array([[0.0, 0.0]]), emitter=jnp.array([0.0, 3000.0]),
                        array_angles=jnp.array([0.0]))  # broadside: range and bearing
    f1 = systems.fisher_information(one, "dpd_unknown_t0")
    fb = systems.aoa_fisher_deterministic(one)
    np.testing.assert_allclose(f1, fb, atol=1e-12 * float(jnp.max(jnp.abs(dpd_fisher(one)))))
    assert np.isinf(systems.error_bound(one, "dpd_unknown_t0"))


def test_error_bounds_are_differentiable_and_nan_free(x64):
    sc = random_scene(jax.random.PRNGKey(9), L=3)
    h = 1e-2
    for s in systems.SYSTEMS:
        f = jax.jit(lambda st, s=s: systems.error_bound(sc.replace(stations=st), s))
        g = jax.grad(f)(sc.stations)
        fd = np.zeros(sc.stations.shape)
        for i in range(3):
            for c in range(2):
                e = jnp.zeros_like(sc.stations).at[i, c].set(h)
                fd[i, c] = (f(sc.stations + e) - f(sc.stations - e)) / (2 * h)
        assert rel(g, fd) <= 1e-5, (s, g, fd)
    # Singular geometries: collinear endfire stations (no bearing, range along one line), a station
    # on the emitter, coincident stations: +inf or finite, never NaN, with finite gradients.
    cases = [make_scenario(stations=jnp.array([[1000.0, 0.0], [3000.0, 0.0]]), emitter=jnp.zeros(2),
                           array_angles=jnp.array([0.0, 0.0])),
             make_scenario(stations=jnp.array([[0.0, 0.0], [2000.0, 0.0], [0.0, 2000.0]]), emitter=jnp.zeros(2),
                           array_angles=jnp.zeros(3)),
             make_scenario(stations=jnp.array([[2000.0, 0.0], [2000.0, 0.0], [2000.0, 0.0]]), emitter=jnp.zeros(2))]
    for sc in cases:
        for s in systems.SYSTEMS:
            b = systems.error_bound(sc, s)
            g = jax.grad(lambda st, s=s, sc=sc: systems.error_bound(sc.replace(stations=st), s))(sc.stations)
            assert not np.isnan(b), s
            assert np.all(np.isfinite(g)), s
    for s in systems.SYSTEMS:
        assert np.isinf(systems.error_bound(cases[0], s)), s
    assert np.isinf(systems.error_bound(cases[2], "aoa"))  # all bearings along one line


def test_bad_system_names_the_field():
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2000.0]]), emitter=jnp.zeros(2))
    with pytest.raises(ValueError, match="^system"):
        systems.error_bound(sc, "tdoa")


def test_unknown_t0_estimate_is_exact_on_noise_free_data_anywhere(x64):
    key = jax.random.PRNGKey(0)
    est = jax.jit(lambda u, sc: systems.estimate_unknown_t0(u, sc, bounds=MAP))
    worst, worst_t0 = 0.0, 0.0
    for i in range(8):
        k1, k2, k3, key = jax.random.split(key, 4)
        emitter = jax.random.uniform(k1, (2,), minval=-4900.0, maxval=4900.0)
        stations = jax.random.uniform(k2, (3 + i % 2, 2), minval=-5000.0, maxval=5000.0)
        sc = make_scenario(stations=stations, emitter=emitter, key=k2,
                           gains=jnp.exp(2j * jnp.pi * jax.random.uniform(k3, (3 + i % 2,))))
        t0 = float(jax.random.uniform(k3, (), minval=-1e-4, maxval=1e-4))
        u = systems.apply_transmit_time(sc.gains[:, None, None] * response(sc, sc.emitter), sc.freqs, t0)
        p, t0_hat = est(u, sc)
        worst = max(worst, float(jnp.linalg.norm(p - emitter)))
        period = 1.0 / float(sc.freqs[1] - sc.freqs[0])
        dt = (float(t0_hat) - t0) / period
        worst_t0 = max(worst_t0, abs(dt - round(dt)) * period)
    assert worst < 0.01, worst
    assert worst_t0 * 299_792_458.0 < 0.01, worst_t0  # t0 exact modulo the delay period


# ---------------------------------------------------------------------------------------
# TWO-STEP ESTIMATORS
# ---------------------------------------------------------------------------------------
def _scene(key, L, M):
    """A random geometry anywhere on the map (vmappable: no validation), random axes and gains."""
    from dpdjax.physics import Scenario, centred_freqs, unit_waveform
    ks = jax.random.split(key, 5)
    return Scenario(stations=jax.random.uniform(ks[0], (L, 2), minval=-5000.0, maxval=5000.0),
                    array_angles=jax.random.uniform(ks[1], (L,), minval=-np.pi, maxval=np.pi),
                    emitter=jax.random.uniform(ks[2], (2,), minval=-4900.0, maxval=4900.0),
                    freqs=centred_freqs(), waveform=unit_waveform(ks[3]),
                    gains=jnp.exp(2j * jnp.pi * jax.random.uniform(ks[4], (L,))), noise_var=jnp.ones(L),
                    n_elements=M)


def test_two_step_estimators_are_exact_on_noise_free_data(x64):
    """Bearing triangulation (dpd statistic and aoa snapshots) and Chan + Gauss-Newton TDOA (with an
    unknown transmit time) recover the emitter within 1e-6 m on random geometries."""
    from dpdjax import two_step

    def errors(key, L, M):
        sc = _scene(key, L, M)
        u = sc.gains[:, None, None] * response(sc, sc.emitter)
        t0 = jax.random.uniform(jax.random.fold_in(key, 1), (), minval=-1e-4, maxval=1e-4)
        z = systems.steering(sc, sc.emitter)[:, None, :] * jnp.exp(2j * jnp.arange(5.0))[None, :, None]
        out = [two_step.estimate_bearing_two_step(u, sc), two_step.estimate_aoa_two_step(z, sc),
               two_step.estimate_tdoa_two_step(systems.apply_transmit_time(u, sc.freqs, t0), sc)]
        return jnp.stack([jnp.linalg.norm(p - sc.emitter) for p in out])

    for (L, M), seed in (((4, 2), 0), ((5, 3), 1)):
        keys = jax.random.split(jax.random.PRNGKey(seed), 12)
        err = np.asarray(jax.jit(jax.vmap(lambda k: errors(k, L, M)))(keys))
        assert np.max(err) < 1e-6, (L, M, err.max(axis=0))


def test_chan_three_stations_returns_both_hyperbola_intersections(x64):
    """With three stations two TDOAs fix two hyperbolae that can cross twice: the truth is a root."""
    from dpdjax import two_step
    keys = jax.random.split(jax.random.PRNGKey(3), 8)

    def err(k):
        sc = _scene(k, 3, 2)
        r = jnp.linalg.norm(sc.emitter - sc.stations, axis=1)
        cands, valid = two_step.chan_tdoa(sc.stations, r[1:] - r[0], jnp.eye(2))
        return jnp.min(jnp.where(valid, jnp.linalg.norm(cands - sc.emitter, axis=1), jnp.inf))

    assert float(jnp.max(jax.jit(jax.vmap(err))(keys))) < 1e-6
    with pytest.raises(ValueError, match="^stations"):
        two_step.tdoa_fix(jnp.zeros((2, 2)), jnp.zeros(2), jnp.ones(2))
