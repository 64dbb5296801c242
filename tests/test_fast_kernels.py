"""The environment's fast path against its reference: the same random numbers (dpdjax.rng), phase
factors to 1e-7 (dpdjax.fastmath), the closed-form Newton step against autodiff, and the fast
environment's episodes against the reference environment's on the same keys."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax import rng
from dpdjax.env import FAST_KERNELS, EnvConfig, LocationEnv, known_scenario, materialized
from dpdjax.estimator import cost_from_statistic, neg_log_cost_derivatives, refine
from dpdjax.fastmath import CIS_MAX_ABS, cis, sincos
from dpdjax.physics import World, response, sample_statistic

KEYS = [jax.random.PRNGKey(0), jax.random.PRNGKey(2 ** 31 + 7), jax.random.key(11)]
SHAPES = [(), (5,), (3, 32, 4), (0,), (7, 1, 3), (2, 3, 32, 4)]


@pytest.mark.parametrize("k", range(len(KEYS)))
def test_rng_draws_are_jax_random_bit_for_bit(k):
    key = KEYS[k]
    for shape in SHAPES:
        assert (rng.bits(key, shape) == jax.random.bits(key, shape)).all(), shape
        for lo, hi in [(0.0, 1.0), (-2.0, 5.0)]:
            np.testing.assert_array_equal(rng.uniform(key, shape, minval=lo, maxval=hi),
                                          jax.random.uniform(key, shape, minval=lo, maxval=hi))
        np.testing.assert_array_equal(rng.normal(key, shape), jax.random.normal(key, shape))


def test_rng_inside_jit_and_vmap_and_its_fallbacks():
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    ours = jax.jit(jax.vmap(lambda k: rng.normal(k, (3, 32, 4))))(keys)
    theirs = jax.jit(jax.vmap(lambda k: jax.random.normal(k, (3, 32, 4))))(keys)
    np.testing.assert_array_equal(ours, theirs)
    rbg = jax.random.key(3, impl="rbg")  # another implementation: handed to jax.random
    np.testing.assert_array_equal(rng.normal(rbg, (4,)), jax.random.normal(rbg, (4,)))
    np.testing.assert_array_equal(rng.normal(KEYS[0], (4,), jnp.float16), jax.random.normal(KEYS[0], (4,), jnp.float16))


def test_unrolled_threefry_lowering_gives_jax_rolled_bits():
    """dpdjax.rng.set_threefry_lowering lowers JAX's Threefry on CPU unrolled: no rolled loop
    left in a program of jax.random calls, and the same bits as JAX's rolled CPU lowering for
    splits, raw bits, categorical draws and gamma draws (a rejection loop); import dpdjax
    leaves JAX's lowering unless DPDJAX_UNROLLED_THREEFRY=1."""
    assert not rng.threefry_unrolled()  # JAX's default stands
    def draws(key):
        k1, k2, k3 = jax.random.split(key, 3)
        logits = jnp.linspace(-1.0, 1.0, 5 * 7).reshape(5, 7)
        return (jax.random.split(k1, 17), jax.random.bits(k2, (64, 3)),
                jax.random.categorical(k3, logits), jax.random.gamma(k1, 448.0, (6,)))
    keys = jax.random.split(jax.random.PRNGKey(9), 8)
    out, loops = {}, {}
    try:
        for unrolled in (False, True):
            assert rng.set_threefry_lowering(unrolled)
            program = jax.jit(jax.vmap(draws)).lower(keys).compile()  # a new trace: this lowering
            loops[unrolled] = program.as_text().count(" while(")
            out[unrolled] = program(keys)
            hashes_only = jax.jit(jax.vmap(lambda k: draws(k)[:3])).lower(keys).compile()
            assert (" while(" in hashes_only.as_text()) == (not unrolled)
    finally:
        rng.set_threefry_lowering(False)
    for rolled, unrolled in zip(out[False][:3], out[True][:3]):
        np.testing.assert_array_equal(unrolled, rolled)
    np.testing.assert_allclose(out[True][3], out[False][3], rtol=2e-7)  # the same draws, to float32 rounding
    assert 0 < loops[True] < loops[False]  # gamma's rejection loops stay, its hashes' loops go
    assert not rng.apply_if_requested({})
    assert not rng.threefry_unrolled()
    try:
        assert rng.apply_if_requested({rng.UNROLLED_ENV: "1"}) and rng.threefry_unrolled()
    finally:
        rng.set_threefry_lowering(False)


def test_cis_accuracy_over_its_stated_range():
    rs = np.random.default_rng(0)
    x = np.concatenate([rs.uniform(-CIS_MAX_ABS, CIS_MAX_ABS, 100_000), rs.uniform(-10, 10, 100_000),
                        np.arange(-64, 65) * np.pi / 4, [0.0, -0.0, 1e-30]]).astype(np.float32)
    z = np.asarray(jax.jit(cis)(jnp.asarray(x)))
    err = np.abs(z - np.exp(1j * x.astype(np.float64)))
    assert err.max() <= 1e-7, err.max()
    s, c = sincos(jnp.asarray(x))
    assert np.all(np.abs(np.asarray(s) ** 2 + np.asarray(c) ** 2 - 1) < 1e-6)
    x64 = np.linspace(-3, 3, 7)
    np.testing.assert_array_equal(np.asarray(cis(jnp.asarray(x64, jnp.float32).astype(jnp.float32))).shape, (7,))


@pytest.mark.parametrize("sums", ["direct", "horner"])
def test_closed_form_newton_terms_equal_autodiff(x64, sums):
    world = World.default()
    env = LocationEnv(EnvConfig())
    n = 12
    ks = jax.random.split(jax.random.PRNGKey(0), 3 * n).reshape(3, n, 2)

    def errors(k_start, k_noise, k_point):
        st = env.sample_starts(k_start, world).astype(jnp.float64) * 0.5
        truth = world.scenario(st)
        u, nh = sample_statistic(k_noise, truth)
        known = known_scenario(world, truth.stations, nh)
        p = jnp.array([30.0, -40.0]) + 300 * jax.random.normal(k_point, (2,), jnp.float64)
        neg_log = lambda q: -jnp.log(cost_from_statistic(u, known, q[None])[0])
        ours = neg_log_cost_derivatives(u, known, p, sums=sums)
        ref = (neg_log(p), jax.grad(neg_log)(p), jax.hessian(neg_log)(p))
        return jnp.stack([jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)) for a, b in zip(ours, ref)])

    worst = float(jnp.max(jax.jit(jax.vmap(errors))(*ks)))
    assert worst < 1e-9, worst


def test_refine_closed_form_and_polynomial_trig_track_like_the_reference():
    world = World.default()
    env = LocationEnv(EnvConfig())
    h = world.half_extent
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    st = jax.jit(jax.vmap(env.sample_starts, in_axes=(0, None)))(keys, world)
    u, known = jax.jit(jax.vmap(lambda k, s: env.sense(k, world, world.scenario(s))))(keys, st)
    p0 = jnp.tile(jnp.array([150.0, -120.0]), (64, 1))
    run = lambda **kw: jax.jit(jax.vmap(lambda u, k, p: refine(u, k, p, radius=200.0, n_iter=3,
                                                                bounds=((-h, h), (-h, h)), **kw)))(u, known, p0)
    ref = run()
    for kw in [dict(derivatives="closed_form"), dict(derivatives="closed_form", trig="polynomial"),
               dict(derivatives="horner"), dict(derivatives="horner", trig="polynomial")]:
        d = jnp.linalg.norm(run(**kw) - ref, axis=-1)  # metres: float32 rounding (a step accepted on one
        assert float(jnp.median(d)) < 5e-3 and float(jnp.max(d)) < 1.0, kw  # side of the test, rejected on the other)
    assert float(jnp.max(jnp.abs(ref - p0))) > 10.0  # the steps moved


def test_polynomial_response_matches_the_reference():
    world = World.default()
    sc = world.scenario(jnp.array([[3000.0, 200.0], [-2500.0, 3100.0], [400.0, -4200.0]]))
    np.testing.assert_allclose(response(sc, sc.emitter, "polynomial"), response(sc, sc.emitter), atol=3e-6)
    u_ref, n_ref = sample_statistic(jax.random.PRNGKey(0), sc)
    u_fast, n_fast = sample_statistic(jax.random.PRNGKey(0), sc, "polynomial")
    np.testing.assert_array_equal(n_fast, n_ref)  # the same draws
    np.testing.assert_allclose(u_fast, u_ref, atol=1e-5 * float(jnp.max(jnp.abs(u_ref))))


def test_materialized_returns_the_function_values():
    fn = lambda: (jnp.arange(3.0) * 2, {"a": jnp.ones((2, 2), jnp.int32)})
    out = jax.jit(lambda: materialized(fn))()
    np.testing.assert_array_equal(out[0], fn()[0])
    np.testing.assert_array_equal(out[1]["a"], fn()[1]["a"])


def test_fast_environment_follows_the_reference_on_the_same_keys():
    """Same keys, same actions: the geometry is identical, so the reward agrees to float32
    rounding (the rational form of the bound: another order of the same arithmetic);
    observations and the tracked estimate agree to rounding over a whole episode."""
    cfg = EnvConfig(t_max=8)
    fast = cfg.fast()
    assert all(getattr(fast, k) == v for k, v in FAST_KERNELS.items())
    n = 8

    def episode(config):
        env = LocationEnv(config)
        params = env.default_params()

        def body(state, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (n, config.n_stations), 0, config.n_actions)
            obs, state, r, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, n), state, a,
                                                                                  params)
            return state, (r, obs.agents, obs.central, state.estimate)

        @jax.jit  # reset and steps in one program
        def run():
            obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), n), params)
            return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), config.t_max))[1]
        return run()

    r0, a0, c0, e0 = episode(cfg)
    r1, a1, c1, e1 = episode(fast)
    np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-5)  # r = -log10 B: 1e-5 is 2.3e-5 relative in B
    np.testing.assert_allclose(a1, a0, atol=2e-3)
    np.testing.assert_allclose(c1, c0, atol=2e-3)
    assert float(jnp.max(jnp.abs(e1 - e0))) < 2.0  # metres, over 8 tracked steps
    assert float(jnp.mean(jnp.abs(e1 - e0))) < 0.1


@pytest.mark.parametrize("system,n_emitters", [("dpd", 1), ("aoa", 1), ("dpd", 2)])
def test_rational_bound_form_is_the_scenario_bound(system, n_emitters):
    """``bound_form="rational"`` gives the reward's bound of the true scenario to float32
    rounding, vmapped over episodes on random maps (each with its own emitter) as the
    generalist presets run it; systems and H >= 2 without a rational form keep their own bound."""
    ref = LocationEnv(EnvConfig(system=system, n_emitters=n_emitters))
    rat = LocationEnv(EnvConfig(system=system, n_emitters=n_emitters, bound_form="rational"))
    keys = jax.random.split(jax.random.PRNGKey(4), 16)
    if n_emitters == 1:
        worlds = jax.vmap(lambda k: World.random(k, random_emitter=True))(keys)
    else:
        worlds = jax.tree.map(lambda x: jnp.broadcast_to(x, (16,) + jnp.shape(x)), World.default(n_emitters))
    stations = jax.vmap(ref.sample_starts)(keys, worlds)
    stations = stations.at[:, 1].set(jax.random.uniform(jax.random.PRNGKey(5), (16, 2), minval=-4e3, maxval=4e3))
    stations = jax.vmap(lambda w, s: w.project(s))(worlds, stations)

    def bounds(env):
        return jax.jit(jax.vmap(lambda w, s: env.true_bound(w, s, env.truth(w, s))))(worlds, stations)
    b_ref, b_rat = bounds(ref), bounds(rat)
    assert np.all(np.isfinite(b_ref)) and float(jnp.min(b_ref)) > 0
    if system == "dpd" and n_emitters == 1:
        np.testing.assert_allclose(b_rat, b_ref, rtol=1e-5)
    else:
        np.testing.assert_array_equal(b_rat, b_ref)


@pytest.mark.parametrize("field,value", [("trig", "fast"), ("tracker_derivatives", "numeric"), ("reset_refine", -1),
                                         ("reset_search", "grid"), ("bound_form", "exact")])
def test_fast_path_fields_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        EnvConfig(**{field: value})


@pytest.mark.parametrize("trig", ["xla", "polynomial"])
def test_materialized_statistic_is_the_same_draw(trig):
    """sample_statistic(materialize=True) stores its mean and normal draws before combining
    them (the fast path's fusion boundary): the same draws, so the statistic is equal to the
    last bit (XLA may contract mean + scale * noise into one rounding or two) and the noise
    estimate is unchanged."""
    env = LocationEnv(EnvConfig())
    world = env.default_params().world
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    truth = jax.vmap(world.scenario)(jax.vmap(lambda k: env.sample_starts(k, world))(keys))
    draw = lambda m: jax.jit(jax.vmap(lambda k, t: sample_statistic(k, t, trig, m)))(keys, truth)
    (u0, n0), (u1, n1) = draw(False), draw(True)
    np.testing.assert_array_equal(n1, n0)
    assert float(jnp.max(jnp.abs(u1 - u0))) <= 2 * float(jnp.finfo(jnp.float32).eps) * float(jnp.max(jnp.abs(u0)))


@pytest.mark.parametrize("trig", ["xla", "polynomial"])
def test_horner_cost_is_the_direct_sum(trig):
    """Eq. 14 by Horner's rule over the bins equals the direct sum to float32 rounding at random
    points and at a station (r = 0); the FFT table is ~1% off (float64: the next test)."""
    world = World.default()
    env = LocationEnv(EnvConfig())
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    st = jax.vmap(env.sample_starts, in_axes=(0, None))(keys, world)
    u, known = jax.vmap(lambda k, s: env.sense(k, world, world.scenario(s)))(keys, st)
    pts = jnp.concatenate([jax.random.uniform(jax.random.PRNGKey(6), (200, 2), minval=-5e3, maxval=5e3),
                           st[0, :1]])  # the last point is episode 0's first station
    cost = lambda m: jax.jit(jax.vmap(lambda u, k: cost_from_statistic(u, k, pts, method=m, trig=trig)))(u, known)
    direct, horner = cost("direct"), cost("horner")
    assert bool(jnp.all(jnp.isfinite(horner)))
    assert float(jnp.max(jnp.abs(horner - direct) / jnp.max(direct, -1, keepdims=True))) < 1e-5
    assert float(jnp.max(jnp.abs(cost("fft") - direct) / jnp.max(direct, -1, keepdims=True))) > 1e-4


def test_horner_cost_in_float64(x64):
    world = World.default()
    env = LocationEnv(EnvConfig())
    st = env.sample_starts(jax.random.PRNGKey(1), world).astype(jnp.float64)
    truth = world.scenario(st)
    u, nh = sample_statistic(jax.random.PRNGKey(2), truth)
    known = known_scenario(world, truth.stations, nh)
    pts = jax.random.uniform(jax.random.PRNGKey(3), (50, 2), jnp.float64, -5e3, 5e3)
    d, h = (cost_from_statistic(u, known, pts, method=m) for m in ("direct", "horner"))
    np.testing.assert_allclose(h, d, rtol=1e-12 * 32, atol=1e-12 * float(jnp.max(d)))


def test_horner_reset_search_finds_the_fft_search_estimate():
    """The fast path's reset (grid search by Horner's rule) ends where the reference FFT search
    ends: the same grid point wins, so the refined estimates agree to float32 rounding."""
    base = EnvConfig()
    params = LocationEnv(base).default_params()
    keys = jax.random.split(jax.random.PRNGKey(8), 128)
    est = lambda cfg: jax.jit(jax.vmap(LocationEnv(cfg).reset, in_axes=(0, None)))(keys, params)[1].estimate
    d = jnp.linalg.norm(est(dataclasses.replace(base, reset_search="horner")) - est(base), axis=-1)
    assert float(jnp.median(d)) < 1e-2 and float(jnp.mean(d < 1.0)) >= 0.99, (float(jnp.median(d)), float(jnp.max(d)))


def test_stored_horner_sums_change_nothing_but_the_program(monkeypatch):
    """The tracker's Horner sums stored once (dpdjax.estimator._stored) give the Newton step
    and its gradient of the former program (sums recomputed per derivative entry) to float32
    rounding: the stored form stays differentiable in reverse mode."""
    from dpdjax import estimator
    env = LocationEnv(EnvConfig().fast())
    params = env.default_params()
    world = params.world
    _, state = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), 4), params)
    truth = jax.vmap(world.scenario)(state.stations)
    u, known = jax.vmap(env.sense, (0, None, 0))(jax.random.split(jax.random.PRNGKey(2), 4), world, truth)
    start = state.estimate + jnp.array([40.0, -25.0])
    f = lambda est: jnp.sum(jax.vmap(env.track, (0, 0, 0, None))(u, known, est, world))
    out = {}
    for store in (False, True):
        monkeypatch.setattr(estimator, "_STORE_SUMS", store)
        out[store] = (jax.jit(jax.vmap(env.track, (0, 0, 0, None)))(u, known, start, world),
                      jax.jit(jax.grad(f))(start))
    moved = np.abs(np.asarray(out[True][0] - start)).max()
    assert moved > 1.0  # the step does something
    for a, b in zip(out[False], out[True]):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-3)
    assert np.abs(np.asarray(out[True][1])).max() > 0
