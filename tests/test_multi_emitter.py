"""H emitters (paper eqs. 1, 12-15 with H transmitters): the H = 1 path equals the single-emitter
API, eq. 12 separates the emitters, the sampled statistic has the synthesized distribution, the
closed-form 2H x 2H Fisher information equals Slepian-Bangs by autodiff, and the estimator finds
every emitter and reaches the per-emitter bound."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_scene
from dpdjax.crlb import (crlb_fim, crlb_fim_multi, crlb_multi, decoupled_fisher_information, error_bound,
                         error_bounds_multi, fisher_information, fisher_information_multi, slepian_bangs_multi)
from dpdjax.estimator import (cost_from_statistic, dpd_statistic, dpd_statistic_multi, estimate,
                              estimate_each_from_statistic, estimate_multi, joint_cost_from_statistic,
                              noise_estimate, noise_estimate_multi, refine_joint)
from dpdjax.physics import (MultiScenario, centred_freqs, correlated_waveforms, effective_energy,
                            make_multi_scenario, mean_signal, mean_signal_multi, multi_statistic_mean,
                            sample_statistic, sample_statistic_multi, synthesize, synthesize_multi,
                            waveform_gram)

MAP = ((-5000.0, 5000.0), (-5000.0, 5000.0))


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def random_multi_scene(key, H, *, L=None, M=None, J=None, K=None, rho=0.5, span=4000.0, freq_offset=0.0):
    """Random scene with H emitters, waveforms correlated at ``rho`` (non-constant energy over bins)."""
    ks = jax.random.split(key, 12)
    L = int(jax.random.randint(ks[0], (), 2, 6)) if L is None else L
    M = int(jax.random.randint(ks[1], (), 2, 5)) if M is None else M
    J = int(jax.random.randint(ks[2], (), 4, 17)) if J is None else J
    K = int(jax.random.randint(ks[3], (), H, H + 6)) if K is None else K
    stations = jax.random.uniform(ks[4], (L, 2), minval=-span, maxval=span)
    emitters = jax.random.uniform(ks[5], (H, 2), minval=-span / 4, maxval=span / 4)
    level = 0.3 + jax.random.uniform(ks[6], (H, J, 1))  # bin- and emitter-dependent energy
    wf = correlated_waveforms(ks[7], H, rho, J, K) * level
    gains = (0.2 + jax.random.uniform(ks[8], (L, H))) * jnp.exp(2j * jnp.pi * jax.random.uniform(ks[9], (L, H)))
    angles = jax.random.uniform(ks[10], (L,), minval=-jnp.pi, maxval=jnp.pi)
    noise = 0.5 + jax.random.uniform(ks[11], (L,)) * 2
    return make_multi_scenario(stations=stations, emitters=emitters, array_angles=angles,
                               freqs=centred_freqs(J) + freq_offset, waveforms=wf, gains=gains,
                               noise_var=noise, n_elements=M)


# ---------------------------------------------------------------------------------------
# H = 1 IS THE SINGLE-EMITTER API
# ---------------------------------------------------------------------------------------
def test_single_emitter_path_matches_scenario_api(x64):
    @jax.jit  # one program per shape (op by op, every operation would compile on its own)
    def both_paths(sc, ms, key):
        z, z_m = synthesize(key, sc), synthesize_multi(key, ms)
        u, s2 = sample_statistic(key, sc)
        u_m, s2_m = sample_statistic_multi(key, ms)
        pts = sc.emitter + jnp.array([[0.0, 0.0], [37.0, -12.0], [-400.0, 250.0]])
        return dict(
            mean=(mean_signal_multi(ms), mean_signal(sc)), z=(z_m, z),
            dpd=(dpd_statistic_multi(z, ms)[0], dpd_statistic(z, sc)), noise=(noise_estimate_multi(z, ms),
                                                                             noise_estimate(z, sc)),
            u=(u_m[0], u), s2=(s2_m, s2), energy=(effective_energy(ms.waveforms)[0], jnp.sum(jnp.abs(sc.waveform) ** 2, -1)),
            fim=(fisher_information_multi(ms), fisher_information(sc), decoupled_fisher_information(ms)[0]),
            crlb=(crlb_fim_multi(ms), crlb_fim(sc)), bound=(error_bounds_multi(ms), error_bound(sc)[None]),
            # The joint cost is eq. 14 / (M S) for H = 1.
            cost=(jnp.stack([joint_cost_from_statistic(u_m, ms, p[None]) for p in pts])
                  * sc.n_elements * jnp.sum(jnp.abs(sc.waveform) ** 2), cost_from_statistic(u, sc, pts)))

    for seed in range(3):  # one shape (one compile); random geometry, waveform, gains, noise, bin offset
        sc = random_scene(jax.random.PRNGKey(40 + seed), L=3, M=3, J=8, K=4, freq_offset=3e5 * seed)
        r = both_paths(sc, MultiScenario.from_scenario(sc), jax.random.PRNGKey(seed))
        np.testing.assert_allclose(*r["mean"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(*r["z"], rtol=0, atol=1e-12)  # same random draws
        np.testing.assert_allclose(*r["dpd"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(*r["noise"], rtol=1e-12)
        np.testing.assert_allclose(*r["u"], rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(r["u"][1]))))
        np.testing.assert_allclose(*r["s2"], rtol=1e-12)
        np.testing.assert_allclose(*r["energy"], rtol=1e-12)
        f_m, f, f_dec = r["fim"]
        assert rel(f_m, f) <= 1e-12 and rel(f_dec, f) <= 1e-12
        assert rel(*r["crlb"]) <= 1e-9  # two autodiff routes, inverted
        np.testing.assert_allclose(*r["bound"], rtol=1e-12)
        np.testing.assert_allclose(*r["cost"], rtol=1e-10)
    # The estimator: per-emitter eq. 14 is the single-emitter estimate; the joint refinement
    # of H = 1 maximises the same cost, so it stays at its optimum.
    sc = random_scene(jax.random.PRNGKey(7), L=3, M=2, J=32, K=8, span=3000.0)
    z = synthesize(jax.random.PRNGKey(8), sc)
    ms = MultiScenario.from_scenario(sc)
    p = estimate(z, sc, bounds=MAP)

    @jax.jit
    def each_and_joint(z, ms):
        u = dpd_statistic_multi(z, ms)
        p_each = estimate_each_from_statistic(u, ms, bounds=MAP)
        return p_each, refine_joint(u, ms, p_each, bounds=MAP)

    p_each, p_joint = each_and_joint(z, ms)
    np.testing.assert_allclose(p_each[0], p, atol=1e-9)
    np.testing.assert_allclose(p_joint[0], p, atol=1e-6)


# ---------------------------------------------------------------------------------------
# PHYSICS: WAVEFORMS, EQ. 12, SAMPLED STATISTIC
# ---------------------------------------------------------------------------------------
def test_correlated_waveforms_have_the_prescribed_correlation(x64):
    for H, rho in [(2, 0.5), (3, 0.5), (3, -0.3), (2, 0.0)]:
        wf = correlated_waveforms(jax.random.PRNGKey(H), H, rho, 6, 5)
        q = np.asarray(waveform_gram(wf))  # [J, H, H]
        target = 5 * ((1 - rho) * np.eye(H) + rho * np.ones((H, H)))
        np.testing.assert_allclose(q, np.broadcast_to(target, q.shape), atol=1e-12)
        np.testing.assert_allclose(effective_energy(wf), np.full((H, 6), 1.0 / np.linalg.inv(target)[0, 0]),
                                   rtol=1e-12)
    np.testing.assert_allclose(effective_energy(correlated_waveforms(jax.random.PRNGKey(0), 2, 0.5)),
                               8 * 0.75, rtol=1e-12)  # S (1 - rho^2)
    with pytest.raises(ValueError, match="^n_snapshots"):
        correlated_waveforms(jax.random.PRNGKey(0), 4, 0.5, 4, 3)
    with pytest.raises(ValueError, match="^correlation"):
        correlated_waveforms(jax.random.PRNGKey(0), 3, -0.6, 4, 3)


def test_eq12_separates_the_emitters_exactly(x64):
    """Noise-free U_h(l, j) = b_lh gamma_l(p_h)(j): every other emitter removed (corrected eq. 12)."""
    for H in (2, 3):
        ms = random_multi_scene(jax.random.PRNGKey(50 + H), H, rho=0.7)
        u = dpd_statistic_multi(mean_signal_multi(ms), ms)
        a = multi_statistic_mean(ms)
        assert u.shape == (H, ms.n_stations, ms.n_bins, ms.n_elements)
        np.testing.assert_allclose(u, a, atol=1e-11 * float(jnp.max(jnp.abs(a))))
        # Z_zv Z_vv^-1 written literally (Z_zv = (1/K) sum z v^H, Z_vv = (1/K) sum v v^H).
        z = synthesize_multi(jax.random.PRNGKey(0), ms)
        v = jnp.transpose(ms.waveforms, (1, 2, 0))  # [J, K, H]
        K = ms.n_snapshots
        z_zv = jnp.einsum("ljkm,jkh->jlmh", z, jnp.conj(v)) / K
        z_vv = jnp.einsum("jkh,jkg->jhg", v, jnp.conj(v)) / K
        lit = jnp.einsum("jlmh,jhg->gljm", z_zv, jnp.linalg.inv(z_vv))
        np.testing.assert_allclose(dpd_statistic_multi(z, ms), lit, atol=1e-10 * float(jnp.max(jnp.abs(lit))))


def test_sampled_statistic_matches_synthesized_in_distribution(x64):
    """sample_statistic_multi vs eq. 12 on full synthesis: means, H x H covariances (and zero
    pseudo-covariances) per (l, j, m) against each other and against sigma_l^2 Q_j^-1; noise estimates."""
    n = 4000
    ms = random_multi_scene(jax.random.PRNGKey(60), 2, L=2, M=2, J=4, K=5, rho=0.5)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    z_of = lambda k: synthesize_multi(k, ms)
    u_syn = jax.jit(jax.vmap(lambda k: dpd_statistic_multi(z_of(k), ms)))(keys)  # [n, H, L, J, M]
    n_syn = jax.jit(jax.vmap(lambda k: noise_estimate_multi(z_of(k), ms)))(keys)
    u_dir, n_dir = jax.jit(jax.vmap(lambda k: sample_statistic_multi(k, ms)))(keys)
    mean = multi_statistic_mean(ms)
    theory = ms.noise_var[:, None, None, None] * jnp.linalg.inv(waveform_gram(ms.waveforms))[None]  # [L, J, H, H]

    def cov(u):
        d = u - u.mean(0)
        return jnp.einsum("nhljm,ngljm->ljmhg", d, jnp.conj(d)) / n, jnp.einsum("nhljm,ngljm->ljmhg", d, d) / n

    sd = float(jnp.sqrt(jnp.max(jnp.real(jnp.diagonal(theory, axis1=-2, axis2=-1))) / n))
    for u in (u_syn, u_dir):
        np.testing.assert_allclose(u.mean(0), mean, atol=4.5 * sd)
        c, pc = cov(u)
        scale = float(jnp.max(jnp.abs(theory)))
        np.testing.assert_allclose(c, jnp.broadcast_to(theory[:, :, None], c.shape), atol=0.12 * scale)
        assert float(jnp.max(jnp.abs(pc))) < 0.12 * scale  # circular
    c_syn, _ = cov(u_syn)
    c_dir, _ = cov(u_dir)
    # Diagonal (variances) and the normalised cross-correlation of u_1 and u_2 agree.
    var_s, var_d = jnp.real(jnp.diagonal(c_syn, axis1=-2, axis2=-1)), jnp.real(jnp.diagonal(c_dir, axis1=-2, axis2=-1))
    np.testing.assert_allclose(var_s, var_d, rtol=0.12)
    corr = lambda c: c[..., 0, 1] / jnp.sqrt(c[..., 0, 0] * c[..., 1, 1])
    np.testing.assert_allclose(corr(c_syn), corr(c_dir), atol=0.1)
    assert abs(float(jnp.real(jnp.mean(corr(c_dir)))) + 0.5) < 0.05  # Q^-1 of rho = 0.5: correlation -0.5
    np.testing.assert_allclose(n_syn.mean(0), ms.noise_var, rtol=0.02)
    np.testing.assert_allclose(n_syn.mean(0), n_dir.mean(0), rtol=0.02)
    np.testing.assert_allclose(n_syn.std(0), n_dir.std(0), rtol=0.1)


def test_multi_scenario_validation_names_the_field():
    base = dict(stations=jnp.array([[1000.0, 0.0], [0.0, 1000.0]]), emitters=jnp.zeros((2, 2)))
    for kwargs, field in [(dict(emitters=jnp.zeros(2)), "emitters"), (dict(gains=jnp.ones(2)), "gains"),
                          (dict(waveforms=jnp.ones((2, 5, 2))), "waveforms"),
                          (dict(waveforms=jnp.zeros((2, 32, 4)).at[0].set(1.0)), "waveforms"),
                          (dict(noise_var=jnp.array([1.0, 0.0])), "noise_var"),
                          (dict(stations=jnp.zeros((2, 3))), "stations")]:
        with pytest.raises(ValueError, match=f"^{field}"):
            make_multi_scenario(**{**base, **kwargs})


# ---------------------------------------------------------------------------------------
# CRLB: CLOSED FORM, AUTODIFF, ORTHOGONAL WAVEFORMS
# ---------------------------------------------------------------------------------------
def test_closed_form_fim_matches_slepian_bangs(x64):
    both = jax.jit(lambda ms: (fisher_information_multi(ms), slepian_bangs_multi(ms)))
    worst, seen = 0.0, set()
    for i, key in enumerate(jax.random.split(jax.random.PRNGKey(70), 5)):  # each a compile
        H = 2 + i % 2
        ms = random_multi_scene(key, H, rho=[0.5, 0.8, -0.2, 0.3, 0.5][i], freq_offset=[0.0, 7e5][i % 2])
        seen.add((H, ms.n_stations, ms.n_elements))
        closed, auto = both(ms)
        assert closed.shape == (2 * H, 2 * H)
        worst = max(worst, rel(closed, auto))
        np.testing.assert_allclose(closed, closed.T, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(closed))))
        assert float(jnp.min(jnp.linalg.eigvalsh(closed))) > 0
    assert len(seen) >= 4
    assert worst <= 1e-9, worst


def _disjoint_band_scene(key):
    """Two emitters on interleaved bins (disjoint frequency support): Q_j diagonal, singular."""
    ms = random_multi_scene(key, 2, L=3, M=3, J=12, K=4, rho=0.0)
    mask = (jnp.arange(12) % 2 == jnp.arange(2)[:, None])[:, :, None]  # emitter h on bins j = h mod 2
    wf = jnp.where(mask, jnp.exp(2j * jnp.pi * jax.random.uniform(key, (2, 12, 4))), 0.0)
    return ms.replace(waveforms=wf)


def test_orthogonal_waveforms_give_single_emitter_blocks(x64):
    fn = jax.jit(lambda ms: (fisher_information_multi(ms), slepian_bangs_multi(ms)))
    single = jax.jit(fisher_information)
    cases = [random_multi_scene(jax.random.PRNGKey(81), 3, L=4, M=3, J=6, K=5, rho=0.0),  # orthogonal codes
             _disjoint_band_scene(jax.random.PRNGKey(82))]
    for ms in cases:
        f, f_auto = fn(ms)
        H = ms.n_emitters
        assert rel(f, f_auto) <= 1e-9
        blocks = np.asarray(f).reshape(H, 2, H, 2)
        scale = np.max(np.abs(blocks))
        for h in range(H):
            for g in range(H):
                if g != h:
                    assert np.max(np.abs(blocks[h, :, g, :])) <= 1e-12 * scale
            assert rel(blocks[h, :, h, :], single(ms.emitter_scenario(h))) <= 1e-9
        np.testing.assert_allclose(error_bounds_multi(ms), [error_bound(ms.emitter_scenario(h)) for h in range(H)],
                                   rtol=1e-9)


def test_per_emitter_bounds_are_block_traces_and_correlation_costs_information(x64):
    ms = random_multi_scene(jax.random.PRNGKey(90), 3, L=4, rho=0.5)
    crlb_auto = np.linalg.inv(np.asarray(slepian_bangs_multi(ms)))
    expect = [np.sqrt(np.trace(crlb_auto[2 * h:2 * h + 2, 2 * h:2 * h + 2])) for h in range(3)]
    np.testing.assert_allclose(error_bounds_multi(ms), expect, rtol=1e-9)
    np.testing.assert_allclose(crlb_multi(ms), crlb_auto, rtol=1e-8, atol=1e-9 * np.max(np.abs(crlb_auto)))
    # Correlated waveforms can only lose information against each emitter alone, and the
    # decoupled (per-u_h) information is below the joint one.
    alone = np.array([error_bound(ms.emitter_scenario(h)) for h in range(3)])
    joint = np.asarray(error_bounds_multi(ms))
    dec = np.sqrt(np.trace(np.linalg.inv(np.asarray(decoupled_fisher_information(ms))), axis1=1, axis2=2))
    assert np.all(joint >= alone * (1 - 1e-9)) and np.all(dec >= joint * (1 - 1e-9))
    # No position information across the line: collinear endfire stations and emitters -> +inf, no NaN.
    line = make_multi_scenario(stations=jnp.array([[1000.0, 0.0], [3000.0, 0.0]]),
                               emitters=jnp.array([[0.0, 0.0], [-500.0, 0.0]]), array_angles=jnp.zeros(2),
                               waveforms=correlated_waveforms(jax.random.PRNGKey(1), 2, 0.5))
    assert np.all(np.isinf(np.asarray(error_bounds_multi(line))))
    assert not np.any(np.isnan(np.asarray(crlb_multi(line))))


def test_bounds_are_invariant_to_rigid_motion_and_relabelling(x64):
    ms = random_multi_scene(jax.random.PRNGKey(95), 2, L=3, rho=0.5)
    b0 = np.asarray(error_bounds_multi(ms))
    c, s = np.cos(0.7), np.sin(0.7)
    rot = jnp.array([[c, -s], [s, c]])
    shift = jnp.array([1234.0, -321.0])
    moved = ms.replace(stations=ms.stations @ rot.T + shift, emitters=ms.emitters @ rot.T + shift,
                       array_angles=ms.array_angles + 0.7)
    np.testing.assert_allclose(error_bounds_multi(moved), b0, rtol=1e-9)
    swapped = ms.replace(emitters=ms.emitters[::-1], waveforms=ms.waveforms[::-1], gains=ms.gains[:, ::-1])
    np.testing.assert_allclose(error_bounds_multi(swapped), b0[::-1], rtol=1e-9)
    perm = np.array([2, 0, 1])
    st_p = ms.replace(stations=ms.stations[perm], array_angles=ms.array_angles[perm], gains=ms.gains[perm],
                      noise_var=ms.noise_var[perm])
    np.testing.assert_allclose(error_bounds_multi(st_p), b0, rtol=1e-9)


def test_bound_gradient_matches_finite_differences_and_float32_is_accurate(x64):
    ms = random_multi_scene(jax.random.PRNGKey(97), 2, L=3, M=2, J=16, K=4, rho=0.5)
    f = jax.jit(lambda st: jnp.sum(error_bounds_multi(ms.replace(stations=st))))
    g = np.asarray(jax.grad(f)(ms.stations))
    h, fd = 1e-2, np.zeros(g.shape)
    for i in range(g.shape[0]):
        for c in range(2):
            e = jnp.zeros_like(ms.stations).at[i, c].set(h)
            fd[i, c] = (f(ms.stations + e) - f(ms.stations - e)) / (2 * h)
    assert rel(g, fd) <= 1e-5, (g, fd)
    to32 = lambda x: jnp.asarray(np.asarray(x), jnp.complex64 if np.iscomplexobj(x) else jnp.float32)
    with jax.enable_x64(False):
        b32 = np.asarray(error_bounds_multi(jax.tree_util.tree_map(to32, ms)))
    assert b32.dtype == np.float32
    np.testing.assert_allclose(b32, error_bounds_multi(ms), rtol=1e-4)


# ---------------------------------------------------------------------------------------
# ESTIMATOR
# ---------------------------------------------------------------------------------------
def _pair_scene(key, n_stations, separation=500.0):
    """Two emitters ``separation`` apart at a random place and bearing on the map, waveforms at rho = 0.5."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    centre = jax.random.uniform(k1, (2,), minval=-4600.0, maxval=4600.0)
    th = jax.random.uniform(k2, (), minval=-jnp.pi, maxval=jnp.pi)
    off = separation / 2 * jnp.array([jnp.cos(th), jnp.sin(th)])
    stations = jax.random.uniform(k3, (n_stations, 2), minval=-5000.0, maxval=5000.0)
    gains = jnp.exp(2j * jnp.pi * jax.random.uniform(k5, (n_stations, 2)))
    return make_multi_scenario(stations=stations, emitters=jnp.stack([centre - off, centre + off]),
                               waveforms=correlated_waveforms(k4, 2, 0.5), gains=gains)


def test_noise_free_pair_is_found_anywhere_on_the_map(x64):
    """Two emitters 500 m apart (inside one range mainlobe, 468 m), waveforms correlated at 0.5,
    random placements over the whole 10 km map: both found to < 1 cm from noise-free data.
    The estimator sees NaN in place of the true positions and gains."""
    scenes = [_pair_scene(k, 4) for k in jax.random.split(jax.random.PRNGKey(0), 10)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)
    z = jax.jit(jax.vmap(mean_signal_multi))(batch)
    blind = batch.replace(emitters=jnp.full_like(batch.emitters, jnp.nan), gains=jnp.full_like(batch.gains, jnp.nan))
    p = jax.jit(jax.vmap(lambda z, ms: estimate_multi(z, ms, bounds=MAP)))(z, blind)
    err = np.linalg.norm(np.asarray(p - batch.emitters), axis=-1)
    assert err.shape == (10, 2)
    assert err.max() < 0.01, err


def test_float32_noise_free_pair_estimate_is_accurate():
    with jax.enable_x64(True):
        ms64 = _pair_scene(jax.random.PRNGKey(5), 4)
    ms = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x), jnp.complex64 if np.iscomplexobj(x)
                                                      else jnp.float32), ms64)
    p = estimate_multi(mean_signal_multi(ms), ms, bounds=MAP)
    assert p.dtype == jnp.float32
    assert float(jnp.max(jnp.linalg.norm(p - ms.emitters, axis=-1))) < 0.05


@pytest.mark.parametrize("snr_db", [0.0, 10.0])
def test_monte_carlo_rmse_per_emitter_approaches_its_bound(x64, snr_db):
    """Two emitters 500 m apart, waveforms correlated at 0.5, 300 realisations of full synthesis.
    Joint estimate: RMSE_h / sqrt(trace [CRLB]_hh) in [0.9, 1.15]. The per-emitter eq. 14
    estimates from u_h alone reach their own (decoupled) bound instead, which is looser."""
    stations = jnp.array([[2500.0, 300.0], [-1200.0, 2200.0], [-900.0, -2600.0]])
    centre = jnp.array([150.0, -80.0])
    emitters = jnp.stack([centre - jnp.array([250.0, 0.0]), centre + jnp.array([250.0, 0.0])])
    ms = make_multi_scenario(stations=stations, emitters=emitters,
                             waveforms=correlated_waveforms(jax.random.PRNGKey(11), 2, 0.5),
                             gains=jnp.exp(1j * jnp.array([[0.3, -1.0], [1.9, 0.4], [-2.2, 2.8]])),
                             noise_var=jnp.full((3,), 10 ** (-snr_db / 10)))
    bounds = ((-1850.0, 2150.0), (-2080.0, 1920.0))  # +-2 km around the pair
    err_each, err_joint = (np.asarray(e) for e in _monte_carlo(jax.random.PRNGKey(1), ms, bounds))
    joint_ratio = np.sqrt(err_joint.mean(0)) / np.asarray(error_bounds_multi(ms))
    assert np.all((0.9 <= joint_ratio) & (joint_ratio <= 1.15)), joint_ratio
    dec = np.sqrt(np.trace(np.linalg.inv(np.asarray(decoupled_fisher_information(ms))), axis1=1, axis2=2))
    each_ratio = np.sqrt(err_each.mean(0)) / dec
    assert np.all((0.9 <= each_ratio) & (each_ratio <= 1.15)), each_ratio


@functools.partial(jax.jit, static_argnames=("bounds", "n"))
def _monte_carlo(key, ms, bounds, n=300):
    """Squared errors [n, H] of the per-emitter (eq. 14) and the jointly refined estimates."""
    def one(k):
        u = dpd_statistic_multi(synthesize_multi(k, ms), ms)
        p_each = estimate_each_from_statistic(u, ms, bounds=bounds)
        p_joint = refine_joint(u, ms, p_each, bounds=bounds)
        return jnp.sum((p_each - ms.emitters) ** 2, -1), jnp.sum((p_joint - ms.emitters) ** 2, -1)

    return jax.lax.map(one, jax.random.split(key, n), batch_size=50)
