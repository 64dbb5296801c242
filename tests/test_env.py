"""The multi-agent environment: feasibility, reward, episode length, determinism, no leaks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.crlb import error_bound
from dpdjax.env import EnvConfig, EnvParams, LocationEnv, action_displacements, agent_features, known_scenario
from dpdjax.estimator import dpd_statistic, noise_estimate
from dpdjax.physics import World, sample_statistic, synthesize

CFG = EnvConfig(t_max=12)


def random_rollout(env, params, key, n_envs=16):
    keys = jax.random.split(key, n_envs)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    def body(state, k):
        ka, ks = jax.random.split(k)
        a = jax.random.randint(ka, (n_envs, env.config.n_stations), 0, env.config.n_actions)
        obs, state, r, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(ks, n_envs), state, a, params)
        return state, (state, r, done, info, obs)

    return state, jax.lax.scan(body, state, jax.random.split(key, env.config.t_max))[1]


@pytest.fixture(scope="module")
def rollout():
    env = LocationEnv(CFG)
    params = env.default_params()
    return env, params, jax.jit(lambda k: random_rollout(env, params, k))(jax.random.PRNGKey(0))


def test_moves_stay_in_map_and_out_of_disc(rollout):
    env, params, (_, (states, *_)) = rollout
    st = np.asarray(states.stations)
    assert np.all(np.abs(st) <= params.world.half_extent + 1e-3)
    r = np.linalg.norm(st - np.asarray(params.world.emitter), axis=-1)
    assert np.all(r >= params.world.forbidden_radius * (1 - 1e-6))
    # Aggressive inward moves from right next to the disc stay out of it.
    st0 = jnp.array([[1050.0, 0.0], [0.0, -1020.0], [-4990.0, 4990.0]])
    a_in = jnp.array([1 + 4 + 16, 1 + 2 + 16, 1 + 3 + 16])  # 800 m west, north, north-west
    moved = env.move(st0, a_in, params.world)
    assert np.all(np.asarray(params.world.feasible(moved)))


def test_reward_is_scalarised_bound_of_the_state(rollout):
    env, params, (_, (states, rewards, _, info, _)) = rollout
    direct = jax.jit(jax.vmap(jax.vmap(lambda st: error_bound(params.world.scenario(st)))))(states.stations)
    np.testing.assert_allclose(info["bound"], direct, rtol=1e-5)
    np.testing.assert_allclose(states.bound, direct, rtol=1e-5)
    np.testing.assert_allclose(rewards, -np.log10(np.asarray(direct)), rtol=1e-5, atol=1e-6)


def test_episodes_end_at_t_max(rollout):
    env, params, (_, (states, _, done, _, _)) = rollout
    done = np.asarray(done)
    assert not done[:-1].any() and done[-1].all()
    assert np.all(np.asarray(states.t)[-1] == CFG.t_max)


def test_same_key_same_episode():
    env = LocationEnv(CFG)
    params = env.default_params()
    f = jax.jit(lambda k: random_rollout(env, params, k, n_envs=4)[1])
    a, b = f(jax.random.PRNGKey(3)), f(jax.random.PRNGKey(3))
    c = f(jax.random.PRNGKey(4))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0].stations, c[0].stations)


def test_starts_near_the_edge():
    env = LocationEnv(EnvConfig(n_stations=5))
    world = World.default()
    st = jax.jit(jax.vmap(lambda k: env.sample_starts(k, world)))(jax.random.split(jax.random.PRNGKey(0), 200))
    dist_to_edge = world.half_extent - np.max(np.abs(np.asarray(st)), axis=-1)
    assert np.all(dist_to_edge <= env.config.start_band + 1e-3)
    assert np.all(dist_to_edge >= -1e-3)


def test_observations_use_nothing_of_the_emitter_or_noise_field():
    """Features are a function of (signal statistic, own noise estimate, own geometry) only:
    the knowledge scenario carries NaN for the emitter and gains, and the outputs stay finite.
    Changing the noise field or emitter changes observations only through the signals."""
    from dpdjax.estimator import estimate_from_statistic, refine
    world = World.default()
    other = World.random(jax.random.PRNGKey(9), random_emitter=True)
    stations = jnp.array([[3000.0, 1000.0], [-2500.0, 2000.0], [100.0, -4000.0]])
    h = world.half_extent

    @jax.jit  # one program (op-by-op dispatch would compile every operation on its own)
    def views(world, other):
        u, nh = sample_statistic(jax.random.PRNGKey(0), world.scenario(stations))
        known = known_scenario(world, stations, nh, unknown=jnp.nan)
        feats = agent_features(u, known, jnp.array(3), t_max=CFG.t_max, half_extent=world.half_extent)
        # Same signal statistic, a different world (other emitter and noise field).
        feats_other = agent_features(u, known_scenario(other, stations, nh, unknown=jnp.nan), jnp.array(3),
                                     t_max=CFG.t_max, half_extent=other.half_extent)
        # The DPD estimate of the central station uses the same knowledge: NaN-poisoned, still finite.
        p0 = estimate_from_statistic(u, known, bounds=((-h, h), (-h, h)), resolution=200.0)
        return known, feats, feats_other, p0, refine(u, known, p0, n_iter=1)

    known, feats, feats_other, p0, p1 = views(world, other)
    assert np.all(np.isnan(np.asarray(known.emitter))) and np.all(np.isnan(np.asarray(known.gains)))
    assert np.all(np.isfinite(np.asarray(feats)))
    np.testing.assert_allclose(feats, feats_other, rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(p0))) and np.all(np.isfinite(np.asarray(p1)))


def test_sampled_statistic_matches_synthesized_in_distribution(x64):
    world = World.default()
    sc = world.scenario(jnp.array([[3000.0, 1000.0], [-2500.0, 2000.0]]))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    u_syn = jax.jit(jax.vmap(lambda k: dpd_statistic(synthesize(k, sc), sc)))(keys)
    n_syn = jax.jit(jax.vmap(lambda k: noise_estimate(synthesize(k, sc), sc)))(keys)
    u_dir, n_dir = jax.jit(jax.vmap(lambda k: sample_statistic(k, sc)))(keys)
    np.testing.assert_allclose(u_syn.mean(0), u_dir.mean(0), atol=4 * float(jnp.sqrt(u_dir.var(0).max() / 4000)))
    np.testing.assert_allclose(u_syn.var(0), u_dir.var(0), rtol=0.12)
    np.testing.assert_allclose(n_syn.mean(0), n_dir.mean(0), rtol=0.01)
    np.testing.assert_allclose(n_syn.std(0), n_dir.std(0), rtol=0.1)


def test_vmap_over_worlds():
    env = LocationEnv(CFG)
    worlds = jax.jit(jax.vmap(lambda k: World.random(k)))(jax.random.split(jax.random.PRNGKey(0), 3))
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, 0)))(jax.random.split(jax.random.PRNGKey(1), 3),
                                                              EnvParams(world=worlds))
    assert state.stations.shape == (3, 3, 2)
    assert np.all(np.isfinite(np.asarray(state.bound)))


def test_config_validation_names_the_field():
    for kwargs, field in [(dict(n_stations=1), "n_stations"), (dict(central=3), "central"),
                          (dict(t_max=0), "t_max"), (dict(distances=(100.0, -5.0)), "distances")]:
        with pytest.raises(ValueError, match=f"^{field}"):
            EnvConfig(**kwargs)


def _presets_by_environment():
    """One preset per distinct environment and world distribution (alphabetically first): the
    observations depend on nothing else, and the learner-only variants (width, updates,
    shaping) share their base's environment."""
    from dpdjax.config import PRESETS
    first = {}
    for name in sorted(PRESETS):
        cfg = PRESETS[name].config
        first.setdefault((cfg.env, cfg.random_worlds, tuple(sorted(cfg.map_kwargs.items()))), name)
    return sorted(first.values())


@pytest.mark.parametrize("preset", _presets_by_environment())
def test_no_preset_observes_the_truth(preset):
    """For every training preset's environment, on the worlds it trains on (the default map, or
    random maps with a random emitter): the observations and the DPD tracker's estimate computed from the
    same intercepted statistics are identical whatever the true emitter, noise field and gains
    (another world's), and finite although the knowledge carries NaN placeholders."""
    from dpdjax.config import PRESETS
    from dpdjax.rule import init_search
    from dpdjax.train import make_components, sample_env_params
    cfg = PRESETS[preset].config
    parts = make_components(cfg)
    env = parts.env
    worlds = sample_env_params(parts, jax.random.PRNGKey(2), 2).world
    world, other = (jax.tree.map(lambda x: x[i], worlds) for i in (0, 1))
    if not cfg.random_worlds:  # move every emitter (several emitters: the others too)
        extra = None if other.extra_emitters is None else other.extra_emitters + 700.0
        other = other.replace(emitter=other.emitter + 700.0, extra_emitters=extra)
    stations = env.sample_starts(jax.random.PRNGKey(3), world)
    H = cfg.env.n_emitters

    def view(truth_world, u, nh, estimate):
        known = env.known(truth_world, stations, nh)  # default placeholders: NaN
        obs = env.observe(u, known, jnp.array(1), estimate, truth_world)
        if cfg.env.rule_action:  # the rule's proposal, appended to the features, reads the observation
            _, obs, _ = env.guide(init_search(cfg.env.n_stations), obs, truth_world)
        return obs.agents, obs.central, env.track(u, known, estimate, truth_world), known.emitters if H > 1 else known.emitter

    @jax.jit  # one program per preset: sense in the true world, then view it from both worlds
    def both(world, other):
        u, known = env.sense(jax.random.PRNGKey(4), world, env.truth(world, stations))
        est = jnp.array([300.0, -200.0]) if H == 1 else jnp.array([[300.0, -200.0], [3200.0, 300.0]])
        return view(world, u, known.noise_var, est), view(other, u, known.noise_var, est)

    a, b = both(world, other)
    assert np.all(np.isnan(np.asarray(a[3])))  # the emitter placeholder is NaN by default
    for x, y in zip(a[:3], b[:3]):
        assert np.all(np.isfinite(np.asarray(x)))
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


def test_disc_moves_project_stop_or_block_a_move_into_the_forbidden_disc():
    """Known answers on the default map (emitter at the origin, forbidden radius r): from a
    station on the disc's edge, a push towards the emitter at 45 degrees to the radius slides
    it along the edge under "project" and leaves it in place under "stop" and "block"; an
    approach from outside stops where its path meets the edge under "stop", stays under
    "block"; a move that ends outside the disc is the same in every mode."""
    world = World.default()
    r = float(world.forbidden_radius)
    moves = {m: LocationEnv(EnvConfig(disc_moves=m)) for m in ("project", "stop", "block")}
    env = moves["project"]
    disp = np.asarray(action_displacements(env.config), np.float64)
    # the move actions by (unit direction rounded to 3 decimals, length in m)
    idx = {tuple(float(x) for x in np.round(d / np.linalg.norm(d), 3)) + (round(float(np.linalg.norm(d))),): i
           for i, d in enumerate(disp) if np.linalg.norm(d) > 0}
    west_300 = idx[(-1.0, 0.0, 300)]
    south_west_100 = idx[(-0.707, -0.707, 100)]
    north_100 = idx[(0.0, 1.0, 100)]
    edge = jnp.array([[r * (1 + 1e-6), 0.0]])
    far = jnp.array([[r + 200.0, 0.0]])  # 200 m outside the edge, approaching along the radius
    out = {m: np.asarray(e.move(edge, jnp.array([south_west_100]), world)) for m, e in moves.items()}
    slid = out["project"][0]
    np.testing.assert_allclose(np.linalg.norm(slid), r, rtol=1e-5)  # on the edge ...
    assert slid[1] < -60.0  # ... moved along it by the move's tangential part (70.7 m)
    np.testing.assert_allclose(out["stop"], edge, atol=1e-2)
    np.testing.assert_allclose(out["block"], edge, atol=1e-6)
    approach = {m: np.asarray(e.move(far, jnp.array([west_300]), world)) for m, e in moves.items()}
    np.testing.assert_allclose(approach["stop"], [[r, 0.0]], atol=1e-2)  # stops on the edge, on its line
    np.testing.assert_allclose(approach["project"], [[r, 0.0]], atol=1e-2)  # radial: the same point
    np.testing.assert_allclose(approach["block"], far, atol=1e-6)
    # an oblique approach: "stop" ends on the edge on the move's own line, "project" does not
    start = jnp.array([[r + 50.0, 400.0]])
    sw = {m: np.asarray(e.move(start, jnp.array([idx[(-0.707, -0.707, 300)]]), world))[0] for m, e in moves.items()}
    np.testing.assert_allclose(np.linalg.norm(sw["stop"]), r, rtol=1e-5)
    d = sw["stop"] - np.asarray(start[0])
    assert abs(d[0] - d[1]) < 1e-2 and 0 < -d[0] < 300 / np.sqrt(2)  # along (-1, -1), shortened
    assert np.linalg.norm(sw["project"] - sw["stop"]) > 1.0
    # a move that ends outside the disc is the same in every mode
    ok = {m: np.asarray(e.move(edge, jnp.array([north_100]), world)) for m, e in moves.items()}
    for m in ("stop", "block"):
        np.testing.assert_allclose(ok[m], ok["project"], atol=1e-6)
    with pytest.raises(ValueError, match="^disc_moves"):
        EnvConfig(disc_moves="slide")
