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


@jax.jit
def _all_information(sc):
    """(closed forms, autodiff references) for every system, one compile per scene shape."""
    closed = jnp.stack([systems.fisher_information(sc, s) for s in systems.SYSTEMS])
    ref = jnp.stack([systems.slepian_bangs(sc, s, t0=1.7e-5) for s in systems.SYSTEMS])
    return closed, ref, dpd_fisher(sc), systems.error_bound(sc, "dpd"), dpd_error_bound(sc)


def test_closed_forms_match_autodiff_slepian_bangs(x64):
    """Each system's closed form equals jacfwd Slepian-Bangs with its nuisance Schur-complemented,
    on random scenes (non-constant-modulus waveforms, random gains, axes and noise)."""
    worst = np.zeros(len(systems.SYSTEMS))
    worst_t0_term = 0.0
    for seed, (L, M, J, K) in enumerate(((2, 3, 8, 2), (5, 6, 12, 1))):  # compile-bound: 2 shapes
        for rep in range(3):
            sc = random_scene(jax.random.PRNGKey(40 + 10 * seed + rep), L=L, M=M, J=J, K=K)
            closed, ref, f_dpd, b_sys, b_dpd = _all_information(sc)
            assert closed.dtype == jnp.float64
            worst = np.maximum(worst, [rel(closed[i], ref[i]) for i in range(len(systems.SYSTEMS))])
            # The t0 correction itself (F_dpd - F_t0) agrees, not only the sum dominated by F_dpd.
            worst_t0_term = max(worst_t0_term, rel(f_dpd - closed[1], f_dpd - ref[1]))
            np.testing.assert_array_equal(closed[0], f_dpd)
            np.testing.assert_allclose(b_sys, b_dpd, rtol=1e-15)
    assert np.max(worst) <= 1e-9, dict(zip(systems.SYSTEMS, worst))
    assert worst_t0_term <= 1e-9, worst_t0_term


def test_deterministic_aoa_bound_matches_autodiff_and_orders_the_systems(x64):
    sc = random_scene(jax.random.PRNGKey(7), L=3, M=3, J=4, K=2)
    one = make_scenario(stations=jnp.array([[0.0, 0.0]]), emitter=jnp.array([0.0, 3000.0]),
                        array_angles=jnp.array([0.0]), gains=jnp.ones(1, jnp.complex128))

    @jax.jit
    def everything(sc, one):
        bounds = jnp.stack([systems.error_bound(sc, s) for s in systems.SYSTEMS])
        return (systems.aoa_fisher_deterministic(sc), systems.slepian_bangs_aoa_deterministic(sc), bounds,
                systems.fisher_unknown_t0_joint(sc), systems.fisher_information(one, "dpd_unknown_t0"),
                systems.aoa_fisher_deterministic(one), dpd_fisher(one), systems.error_bound(one, "dpd_unknown_t0"))

    det, det_ref, b, joint, f1, f1_bearing, f1_dpd, b1 = everything(sc, one)
    assert rel(det, det_ref) <= 1e-9
    # Less knowledge, larger bound: dpd <= unknown t0 <= (no timing at all) aoa.
    assert b[0] <= b[1] <= b[2], b
    assert float(jnp.trace(jnp.linalg.inv(det))) <= b[2] ** 2
    # Unknown t0: the joint (x, y, c t0) information is positive definite; one broadside station
    # alone keeps only its bearing term (its range is absorbed by t0) and cannot fix a position.
    assert np.all(np.linalg.eigvalsh(np.asarray(joint)) > 0)
    np.testing.assert_allclose(f1, f1_bearing, atol=1e-12 * float(jnp.max(jnp.abs(f1_dpd))))
    assert np.isinf(b1)


@jax.jit
def _bounds_and_grads(stations, sc):
    fns = [lambda st, s=s: systems.error_bound(sc.replace(stations=st), s) for s in systems.SYSTEMS]
    return jnp.stack([f(stations) for f in fns]), jnp.stack([jax.grad(f)(stations) for f in fns])


def test_error_bounds_are_differentiable_and_nan_free(x64):
    sc = random_scene(jax.random.PRNGKey(9), L=3)
    h = 1e-2
    _, g = _bounds_and_grads(sc.stations, sc)
    shifts = jnp.stack([jnp.zeros_like(sc.stations).at[i, c].set(h) for i in range(3) for c in range(2)])
    up = jax.vmap(lambda e: _bounds_and_grads(sc.stations + e, sc)[0])(shifts)
    down = jax.vmap(lambda e: _bounds_and_grads(sc.stations - e, sc)[0])(shifts)
    fd = np.asarray((up - down) / (2 * h)).T.reshape(len(systems.SYSTEMS), 3, 2)
    for i, s in enumerate(systems.SYSTEMS):
        assert rel(g[i], fd[i]) <= 1e-5, (s, g[i], fd[i])
    # Singular geometries: collinear endfire stations (no bearing, range along one line), a station
    # on the emitter, coincident stations: +inf or finite, never NaN, with finite gradients.
    cases = [make_scenario(stations=jnp.array([[1000.0, 0.0], [3000.0, 0.0], [-2000.0, 0.0]]), emitter=jnp.zeros(2),
                           array_angles=jnp.array([0.0, 0.0, 0.0])),
             make_scenario(stations=jnp.array([[0.0, 0.0], [2000.0, 0.0], [0.0, 2000.0]]), emitter=jnp.zeros(2),
                           array_angles=jnp.zeros(3)),
             make_scenario(stations=jnp.array([[2000.0, 0.0], [2000.0, 0.0], [2000.0, 0.0]]), emitter=jnp.zeros(2))]
    for k, case in enumerate(cases):
        b, g = _bounds_and_grads(case.stations, case)
        assert not np.any(np.isnan(b)), k
        assert np.all(np.isfinite(g)), k
        if k == 0:
            assert np.all(np.isinf(b))
        if k == 2:
            assert np.isinf(b[2])  # aoa: all bearings along one line


def test_bad_system_names_the_field():
    sc = make_scenario(stations=jnp.array([[2000.0, 0.0], [0.0, 2000.0]]), emitter=jnp.zeros(2))
    with pytest.raises(ValueError, match="^system"):
        systems.error_bound(sc, "tdoa")


def test_unknown_t0_estimate_is_exact_on_noise_free_data_anywhere(x64):
    key = jax.random.PRNGKey(0)
    est = jax.jit(lambda u, sc: systems.estimate_unknown_t0(u, sc, bounds=MAP))
    worst, worst_t0 = 0.0, 0.0
    for i in range(6):  # one shape (L = 4): one compile
        k1, k2, k3, key = jax.random.split(key, 4)
        emitter = jax.random.uniform(k1, (2,), minval=-4900.0, maxval=4900.0)
        stations = jax.random.uniform(k2, (4, 2), minval=-5000.0, maxval=5000.0)
        sc = make_scenario(stations=stations, emitter=emitter, key=k2,
                           gains=jnp.exp(2j * jnp.pi * jax.random.uniform(k3, (4,))))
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


# ---------------------------------------------------------------------------------------
# MONTE-CARLO: EACH SYSTEM'S ESTIMATOR ATTAINS ITS BOUND
# ---------------------------------------------------------------------------------------
MC_STATIONS = jnp.array([[2500.0, 300.0], [-1200.0, 2200.0], [-900.0, -2600.0]])
MC_EMITTER = jnp.array([150.0, -80.0])
MC_BOUNDS = ((-850.0, 1150.0), (-1080.0, 920.0))  # +-1 km around the emitter
MC_TRIALS = 200


@pytest.mark.parametrize("system", systems.SYSTEMS)
def test_monte_carlo_rmse_attains_each_systems_bound(x64, system):
    """RMSE / bound in [0.9, 1.15] at 0 and +10 dB per element per bin, 200 trials each:
    eq. 14 DPD (dpd), joint (p, t0) DPD (dpd_unknown_t0, t0 = 12.34 us), two-step bearing
    triangulation on the Gaussian-waveform data (aoa)."""
    from dpdjax import two_step
    from dpdjax.estimator import estimate_from_statistic
    from dpdjax.physics import sample_statistic
    base = make_scenario(stations=MC_STATIONS, emitter=MC_EMITTER, gains=jnp.exp(1j * jnp.array([0.3, 1.9, -2.2])))

    def sq_err(key, noise_var):
        sc = base.replace(noise_var=noise_var)
        if system == "aoa":
            p = two_step.estimate_aoa_two_step(systems.synthesize_aoa(key, sc), sc)
        else:
            u, _ = sample_statistic(key, sc)
            if system == "dpd":
                p = estimate_from_statistic(u, sc, bounds=MC_BOUNDS)
            else:
                p, _ = systems.estimate_unknown_t0(systems.apply_transmit_time(u, sc.freqs, 1.234e-5), sc,
                                                   bounds=MC_BOUNDS)
        return jnp.sum((p - sc.emitter) ** 2)

    run = jax.jit(lambda keys, nv: jax.lax.map(lambda k: sq_err(k, nv), keys, batch_size=50))
    keys = jax.random.split(jax.random.PRNGKey(11), MC_TRIALS)
    for snr_db in (0.0, 10.0):
        nv = jnp.full((3,), 10 ** (-snr_db / 10))
        ratio = float(jnp.sqrt(jnp.mean(run(keys, nv))) / systems.error_bound(base.replace(noise_var=nv), system))
        print(f"MC {system} {snr_db:+.0f} dB: RMSE / bound = {ratio:.4f} ({MC_TRIALS} trials)")
        assert 0.9 <= ratio <= 1.15, (system, snr_db, ratio)
