"""The generalist presets and what they stand on: the map distribution (ring-cutting regions),
held-out maps no training run draws, the broadcast DPD estimate, the sense-and-search baseline,
a user's map file (JSON bumps, .npz grid) and ``python -m dpdjax.evaluate --map``."""

import dataclasses
import inspect
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.baselines.adaptive import SearchConfig, ring_slots, search_step, sense_and_search
from dpdjax.baselines.gradient import analytic_optimum_bound
from dpdjax.cli import evaluate_main
from dpdjax.config import GENERAL_2400_PRESETS, GENERAL_400_PRESETS, GENERAL_PRESETS, PRESETS, TrainConfig
from dpdjax.env import EnvConfig, EnvParams, LocationEnv, action_displacements
from dpdjax.errors import UsageError
from dpdjax.evaluation import heldout_worlds
from dpdjax.maps import save_world_json
from dpdjax.physics import World, bilinear
from dpdjax.train import broadcast_world, make_components, sample_env_params


def test_general_presets_are_the_generalist_task():
    for L, name in GENERAL_PRESETS.items():
        c = PRESETS[name].config
        assert c.env.n_stations == L and c.env.t_max == 100
        assert c.random_worlds and c.random_emitter and c.ring_regions >= 1 and c.env.share_estimate
    assert not PRESETS["paper"].config.random_worlds  # the paper preset stays the single-map scenario
    # general is general_pipelined (general_long_final's recipe pipelined, 3,200 updates);
    # general_400 and the 2,400-update presets keep the earlier recipes reproducible
    gp = PRESETS["general_pipelined"]
    assert (PRESETS["general"].config, PRESETS["general"].hparams) == (gp.config, gp.hparams)
    glf = PRESETS["general_long_final"]
    assert gp.config == dataclasses.replace(glf.config, pipeline=True, n_updates=3200) and gp.hparams == glf.hparams
    earlier = {**GENERAL_2400_PRESETS, 3: "general_long_final"}
    for L, name in GENERAL_400_PRESETS.items():
        old, mid, new = PRESETS[name].config, PRESETS[earlier[L]].config, PRESETS[GENERAL_PRESETS[L]].config
        assert old.env == mid.env == new.env and old.map_kwargs == mid.map_kwargs == new.map_kwargs and old.random_worlds
        assert (old.n_updates, old.hidden, old.n_epochs, old.shaping) == (400, 64, 2, "exact")
        assert (mid.n_updates, mid.hidden, mid.n_epochs, mid.shaping, mid.pipeline) == (2400, 32, 1, "terminal_bonus", False)
        assert new == dataclasses.replace(mid, pipeline=True, n_updates=3200)
        assert PRESETS[earlier[L]].hparams == PRESETS[GENERAL_PRESETS[L]].hparams
    with pytest.raises(ValueError, match="ring_regions"):
        TrainConfig(random_worlds=True, n_regions=2, ring_regions=3)
    with pytest.raises(ValueError, match="ring_regions"):
        TrainConfig(ring_regions=1)


def test_ring_regions_cut_the_ring_and_leave_the_other_bumps_as_before():
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    draw = jax.jit(jax.vmap(lambda k: (World.random(k, random_emitter=True),
                                       World.random(k, random_emitter=True, ring_regions=3))))
    before, ring = draw(keys)
    r = np.linalg.norm(np.asarray(ring.region_centres - ring.emitter[:, None]), axis=-1)  # [64, 8]
    R = World.default().forbidden_radius
    assert np.all((r[:, :3] >= 1.1 * R - 1e-3) & (r[:, :3] <= 1.7 * R + 1e-3))
    r_before = np.linalg.norm(np.asarray(before.region_centres - before.emitter[:, None]), axis=-1)
    assert r_before[:, :3].mean() > 2.0 * R  # uniform radii reach far beyond the ring
    np.testing.assert_array_equal(ring.region_centres[:, 3:], before.region_centres[:, 3:])
    np.testing.assert_array_equal(ring.emitter, before.emitter)
    np.testing.assert_array_equal(ring.region_db, before.region_db)
    with pytest.raises(ValueError, match="ring_regions"):
        World.random(jax.random.PRNGKey(0), n_regions=2, ring_regions=3)


def _training_maps(config: TrainConfig, seed: int, n_updates: int) -> np.ndarray:
    """Emitters of the maps a training run draws in its first updates, along the trainer's key
    chain (init_runner: split(PRNGKey(seed))[1]; update_step: split(key, 3) -> (next, rollout,
    permutation); rollout: split(k_roll, 3)[0] -> sample_env_params)."""
    parts = make_components(config)
    key = jax.random.split(jax.random.PRNGKey(seed))[1]
    rollout_keys = []
    for _ in range(n_updates):
        key, k_roll, _ = jax.random.split(key, 3)
        rollout_keys.append(jax.random.split(k_roll, 3)[0])
    draw = jax.jit(jax.vmap(lambda k: sample_env_params(parts, k, config.n_envs).world.emitter))
    return np.asarray(draw(jnp.stack(rollout_keys))).reshape(-1, 2)


def test_heldout_maps_are_not_training_maps():
    """The 256 held-out maps of the general preset (key chain 777) against every map the first
    40 updates of three training seeds draw (15360 maps): no emitter coincides, while maps from
    one chain drawn twice coincide exactly (the comparison can fail)."""
    config = PRESETS["general"].config
    held = np.asarray(heldout_worlds(256, **config.map_kwargs).emitter)
    train = np.concatenate([_training_maps(config, s, 40) for s in (0, 1, 2)])
    d = np.min(np.linalg.norm(held[:, None, :] - train[None, :, :], axis=-1), axis=1)
    assert d.min() > 1e-3, d.min()
    again = np.asarray(heldout_worlds(8, **config.map_kwargs).emitter)
    np.testing.assert_array_equal(again, held[:8])


def _random_walk(env, worlds, n, steps, key, record):
    """``n`` episodes of uniform random actions on ``worlds`` for ``steps`` steps, jitted: the
    reset's observation and ``record(obs, state, reward)`` after each step, stacked over steps."""
    @jax.jit
    def run(key):
        obs, state = jax.vmap(env.reset)(jax.random.split(key, n), worlds)

        def body(c, k):
            obs, state = c
            a = jax.random.randint(k, (n, env.config.n_stations), 0, env.config.n_actions)
            obs, state, r, *_ = jax.vmap(env.step)(jax.random.split(k, n), state, a, worlds)
            return (obs, state), record(obs, state, r)

        return obs, jax.lax.scan(body, (obs, state), jax.random.split(key, steps))[1]

    return jax.device_get(run(key))


def test_share_estimate_broadcasts_the_central_estimate():
    base = EnvConfig(t_max=4).fast()
    shared = dataclasses.replace(base, share_estimate=True)
    assert base.agent_obs_size == 7 and shared.agent_obs_size == 9
    assert shared.central_obs_size == 3 * 9 + 2
    world = World.random(jax.random.PRNGKey(3), random_emitter=True)
    reset = lambda cfg: jax.jit(LocationEnv(cfg).reset)(jax.random.PRNGKey(1), EnvParams(world=world))
    (o0, _), (o1, s1) = reset(base), reset(shared)
    np.testing.assert_allclose(o1.agents[:, :7], o0.agents, rtol=1e-6)
    h = world.half_extent
    np.testing.assert_allclose(o1.agents[:, 7:], (s1.estimate - s1.stations) / h, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="share_estimate"):
        EnvConfig(share_estimate=1)


def test_measured_rise_tracks_the_true_noise_rise():
    """The measured noise rise (clear level minus the station's corrected SNR, from signals
    only) is 0 for the clearest station at reset, never negative, and follows the true noise
    rise of the map along random walks (correlation > 0.9, bias under 3 dB)."""
    config = PRESETS["general"].config
    env = LocationEnv(config.env)
    assert config.env.measured_rise and config.env.agent_obs_size == 10
    worlds = EnvParams(world=heldout_worlds(32, **config.map_kwargs))

    rise = lambda obs: obs.agents[..., -1] * 20.0
    true_rise = lambda obs, state, r: (rise(obs), jax.vmap(lambda w, st: w.noise_db(st))(worlds.world, state.stations))
    o0, (measured, true) = _random_walk(env, worlds, 32, 30, jax.random.PRNGKey(0), true_rise)
    first = rise(o0)
    np.testing.assert_allclose(first.min(-1), 0.0, atol=1e-4)
    assert measured.min() >= -1e-4
    m, t = measured[10:].ravel(), true[10:].ravel()
    assert np.corrcoef(m, t)[0, 1] > 0.9 and abs((m - t).mean()) < 3.0


def test_snr_memory_remembers_where_each_station_received_best():
    """With snr_memory every station's features end with its best spot and SNR so far and the
    best over all stations, relative to where it is: checked against a memory kept by hand
    from the observed positions and SNRs along random walks; the moves, rewards and the other
    features are those without the option; its errors name the field."""
    base = dataclasses.replace(PRESETS["general"].config.env, t_max=12)
    plain, memo = LocationEnv(base), LocationEnv(dataclasses.replace(base, snr_memory=True))
    assert memo.config.agent_obs_size == base.agent_obs_size + 6
    assert memo.config.central_obs_size == 3 * (base.agent_obs_size + 6) + 2
    worlds = EnvParams(world=heldout_worlds(8, **PRESETS["general"].config.map_kwargs))

    record = lambda obs, state, r: (obs.agents, r, state.stations)
    (_, (fp, rp, sp)), (o0, (f, r, st)) = (_random_walk(e, worlds, 8, 11, jax.random.PRNGKey(5), record)
                                           for e in (plain, memo))
    f0 = o0.agents
    np.testing.assert_array_equal(st, sp)
    np.testing.assert_array_equal(r, rp)
    F = base.agent_obs_size
    np.testing.assert_allclose(f[..., :F], fp, rtol=1e-6, atol=1e-6)
    feats = np.concatenate([f0[None], f], 0)  # [T+1, N, L, F+6]
    h = float(np.asarray(worlds.world.half_extent))  # every held-out map has the same extent
    snr = feats[..., 3] * 20.0
    pos = feats[..., 0:2] * h
    best, spot = snr[0], pos[0]
    for t in range(feats.shape[0]):
        better = snr[t] > best
        best, spot = np.where(better, snr[t], best), np.where(better[..., None], pos[t], spot)
        g = np.argmax(best, -1)  # [N]
        gbest = np.take_along_axis(best, g[:, None], -1)  # [N, 1]
        gspot = np.take_along_axis(spot, g[:, None, None], 1)  # [N, 1, 2]
        m = feats[t, ..., F:]
        np.testing.assert_allclose(m[..., 0:2] * h, spot - pos[t], atol=0.5)
        np.testing.assert_allclose(m[..., 2] * 20.0, best - snr[t], atol=1e-3)
        np.testing.assert_allclose(m[..., 3:5] * h, gspot - pos[t], atol=0.5)
        np.testing.assert_allclose(m[..., 5] * 20.0, gbest - snr[t], atol=1e-3)
    assert (feats[..., F + 2] >= -1e-6).all() and (feats[..., F + 5] >= feats[..., F + 2] - 1e-6).all()
    assert (np.abs(feats[1:, ..., F:F + 2]).sum(-1) > 0).any()  # the walks moved off their best spots
    with pytest.raises(ValueError, match="snr_memory"):
        EnvConfig(snr_memory=1)
    with pytest.raises(ValueError, match="snr_memory"):
        EnvConfig(n_stations=4, n_emitters=2, snr_memory=True)


# ---------------------------------------------------------------------------------------
# SENSE AND SEARCH
# ---------------------------------------------------------------------------------------
def test_ring_slots_are_evenly_spaced_and_follow_the_bearings():
    b = jnp.array([0.1, 2.2, -2.0])
    s = np.asarray(ring_slots(b))
    gaps = np.sort(np.mod(s - s[0], 2 * np.pi))
    np.testing.assert_allclose(gaps, [0, 2 * np.pi / 3, 4 * np.pi / 3], atol=1e-5)
    assert np.all(np.abs(np.angle(np.exp(1j * (s - np.asarray(b))))) < 0.3)


def test_sense_and_search_reads_only_observations():
    """The rule's decision is a function of its memory and the Observation (and static map
    sizes): its signature has no world, gains or emitter."""
    params = list(inspect.signature(search_step).parameters)
    assert params == ["state", "obs", "env", "half_extent", "forbidden_radius", "config"]


@pytest.fixture(scope="module")
def search_runs():
    """Sense and search on a free-space map, and on held-out general maps with and without its
    search (threshold_db = inf: stations stay on their slots)."""
    env = LocationEnv(PRESETS["general"].config.env)
    run = jax.jit(lambda w, k, cfg: sense_and_search(env, EnvParams(world=w), k, n_envs=16, config=cfg),
                  static_argnums=2)
    free = World.free_space()
    maps = heldout_worlds(16, **PRESETS["general"].config.map_kwargs)
    key = jax.random.PRNGKey(0)
    return dict(env=env, free=free, free_run=run(broadcast_world(free, 16).world, key, SearchConfig()),
                maps=maps, searched=run(maps, key, SearchConfig()),
                unsearched=run(maps, key, SearchConfig(threshold_db=float("inf"))))


def test_sense_and_search_reaches_the_free_space_optimum(search_runs):
    """Without low-SNR regions the rule's ring is the optimum: its final bound is within 3% of
    the closed-form free-space optimum from every start."""
    best = float(analytic_optimum_bound(search_runs["free"], n_stations=search_runs["env"].config.n_stations))
    final = np.asarray(search_runs["free_run"].bounds[-1])
    assert np.all(final < 1.03 * best), (final.max(), best)
    assert np.all(final >= best * (1 - 1e-3))


def test_sense_and_search_leaves_low_snr_regions(search_runs):
    """On held-out maps whose regions cut the ring, searching on measured SNR ends with fewer
    stations in low-SNR regions and a lower bound than staying on the slots."""
    s, u, maps = search_runs["searched"], search_runs["unsearched"], search_runs["maps"]
    assert np.all(np.isfinite(np.asarray(s.bounds)))
    assert np.all(np.asarray(jax.vmap(lambda w, st: w.feasible(st))(maps, s.stations[-1])))
    low_s, low_u = float(np.asarray(s.in_low_snr[-1]).mean()), float(np.asarray(u.in_low_snr[-1]).mean())
    assert low_u > 0.2 and low_s < 0.7 * low_u, (low_s, low_u)
    assert float(np.asarray(s.bounds[-1]).mean()) < float(np.asarray(u.bounds[-1]).mean())


def test_sense_and_search_starts_where_the_agents_start():
    """policy_rollout follows the agents' key chain: the same key gives the same starts."""
    from dpdjax.train import GREEDY, init_runner, rollout
    from dpdjax.config import HParams
    config = dataclasses.replace(PRESETS["test"].config, env=dataclasses.replace(PRESETS["test"].config.env,
                                                                                    t_max=2))
    parts = make_components(config)
    runner = init_runner(parts, jax.random.PRNGKey(0), HParams())
    worlds = broadcast_world(World.default(), 4)
    key = jax.random.PRNGKey(5)
    agents = jax.jit(lambda p, w, k: rollout(parts, p, k, n_envs=4, mode=GREEDY, env_params=w))(runner.params, worlds, key)
    rule = jax.jit(lambda w, k: sense_and_search(parts.env, w, k, n_envs=4))(worlds, key)
    np.testing.assert_array_equal(agents.prev_bounds[0], rule.prev_bounds[0])


# ---------------------------------------------------------------------------------------
# A USER'S MAP
# ---------------------------------------------------------------------------------------
def test_json_map_round_trip(tmp_path):
    w = World.random(jax.random.PRNGKey(4), random_emitter=True)
    path = tmp_path / "map.json"
    save_world_json(path, w, n_stations=3)
    back = World.from_file(path)
    pts = jax.random.uniform(jax.random.PRNGKey(0), (500, 2), minval=-5000, maxval=5000)
    np.testing.assert_allclose(back.noise_db(pts), w.noise_db(pts), atol=1e-4)
    np.testing.assert_allclose(back.emitter, w.emitter, atol=1e-3)
    assert back.extent == w.extent and back.forbidden_radius == w.forbidden_radius
    d = json.loads(path.read_text())
    d.update(snr_db=20.0, n_elements=6, ref_distance_m=500.0)
    path.write_text(json.dumps(d))
    other = World.from_file(path)
    assert other.n_elements == 6 and other.ref_distance == 500.0 and float(other.snr_db) == 20.0


def test_npz_grid_is_bilinear_and_differentiable(tmp_path):
    """At the nodes the field is the grid; between nodes it is linear along each axis; its
    gradient matches central differences inside a cell."""
    rng = np.random.default_rng(0)
    grid = rng.uniform(0, 20, (5, 9))
    path = tmp_path / "map.npz"
    np.savez(path, noise_db=grid, extent_m=8000.0, emitter_m=[100.0, -200.0], forbidden_radius_m=800.0)
    w = World.from_file(path)
    assert w.extent == 8000.0 and w.noise_grid.shape == (5, 9)
    xs, ys = np.linspace(-4000, 4000, 9), np.linspace(-4000, 4000, 5)
    X, Y = np.meshgrid(xs, ys)
    np.testing.assert_allclose(w.noise_db(jnp.stack([X, Y], -1).astype(jnp.float32)), grid, atol=1e-4)
    mid = jnp.array([(xs[2] + xs[3]) / 2, ys[1]], jnp.float32)
    np.testing.assert_allclose(w.noise_db(mid), (grid[1, 2] + grid[1, 3]) / 2, atol=1e-4)
    p = jnp.array([-1234.0, 567.0])
    g = jax.grad(lambda q: bilinear(jnp.asarray(grid), q, 4000.0))(p)
    fd = [(bilinear(jnp.asarray(grid), p + e, 4000.0) - bilinear(jnp.asarray(grid), p - e, 4000.0)) / 2.0
          for e in (jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0]))]
    np.testing.assert_allclose(g, fd, rtol=1e-3)
    assert np.asarray(w.empirical().noise_db(p)) == 0.0


@pytest.mark.parametrize("content, field", [
    ({"emitter_m": [0, 0], "forbidden_radius_m": 1000}, "extent_m"),
    ({"extent_m": 10000, "emitter_m": [0, 0, 1], "forbidden_radius_m": 1000}, "emitter_m"),
    ({"extent_m": 10000, "emitter_m": [0, 0], "forbidden_radius_m": 9000}, "forbidden_radius_m"),
    ({"extent_m": 10000, "emitter_m": [0, 0], "forbidden_radius_m": 1000,
      "regions": [{"centre_m": [0, 0], "std_m": [1, 1], "angle_deg": 0, "peak_db": 3},
                  {"centre_m": [0, 0], "std_m": [-1, 1], "angle_deg": 0, "peak_db": 3}]}, r"regions\[1\].std_m"),
    ({"extent_m": 10000, "emitter_m": [0, 0], "forbidden_radius_m": 1000, "snr": 3}, "snr"),
    ({"extent_m": "big", "emitter_m": [0, 0], "forbidden_radius_m": 1000}, "extent_m"),
])
def test_malformed_json_maps_name_the_field(tmp_path, content, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    with pytest.raises(UsageError, match=field):
        World.from_file(path)


def test_malformed_npz_and_missing_files_name_the_field(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, noise_db=np.zeros(4), extent_m=1e4, emitter_m=[0.0, 0.0], forbidden_radius_m=1e3)
    with pytest.raises(UsageError, match="noise_db"):
        World.from_file(path)
    np.savez(path, extent_m=1e4, emitter_m=[0.0, 0.0], forbidden_radius_m=1e3)
    with pytest.raises(UsageError, match="noise_db"):
        World.from_file(path)
    with pytest.raises(UsageError, match="map"):
        World.from_file(tmp_path / "nowhere.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(UsageError, match="JSON"):
        World.from_file(tmp_path / "x.json")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A few updates of the test preset, written by the CLI."""
    from dpdjax.cli import train_main
    out = tmp_path_factory.mktemp("run") / "r"
    assert train_main(["--preset", "test", "--out", str(out), "--no-progress"]) == 0
    return out


def test_evaluate_on_a_map_file(tiny_run, tmp_path):
    """--map: the policy, the oracle and the baselines on the user's map; ratio_to_oracle is the
    policy's final bound over the oracle's, and the oracle is the best of the baselines."""
    from dpdjax.baselines.suite import SuiteBudget
    from dpdjax.evaluation import evaluate_run_dir
    path = tmp_path / "map.json"
    save_world_json(path, World.default(), n_stations=3)
    budget = SuiteBudget(n_starts=2, steps=10, population=4, generations=2, n_random=4)
    res = evaluate_run_dir(str(tiny_run), str(tmp_path / "ev"), episodes=4, map_path=str(path), budget=budget,
                           fast_compile=True)
    for k in ("final_bound_m", "oracle_bound_m", "ratio_to_oracle", "baselines", "n_episodes"):
        assert k in res
    assert res["n_episodes"] == 4 and res["map"] == str(path)
    assert abs(res["ratio_to_oracle"] - res["final_bound_m"] / res["oracle_bound_m"]) < 1e-5 * res["ratio_to_oracle"]
    assert "sense and search (same starts)" in res["baselines"] and "circle rule" in res["baselines"]
    # the per-episode ratios behind the means, the standard error and the paired differences
    r = {k: np.asarray(v) for k, v in res["per_episode_ratios"].items()}
    assert set(r) == {"agents", "random policy", *res["baselines"]} and all(v.shape == (4,) for v in r.values())
    np.testing.assert_allclose(r["agents"].mean(), res["ratio_to_oracle"], rtol=1e-12)
    np.testing.assert_allclose(r["agents"].std(ddof=1) / 2.0, res["ratio_to_oracle_se"], rtol=1e-12)
    np.testing.assert_allclose(r["random policy"].mean(), res["random_policy_ratio"], rtol=1e-12)
    np.testing.assert_array_equal(r["gradient (true world, oracle)"], 1.0)
    for k, d in res["minus_agents"].items():
        diff = r[k] - r["agents"]
        np.testing.assert_allclose([d["difference"], d["standard_error"]], [diff.mean(), diff.std(ddof=1) / 2.0],
                                   rtol=1e-12, err_msg=k)
        np.testing.assert_allclose(r[k].mean(), res["baseline_ratios"].get(k, res["random_policy_ratio"]), rtol=1e-12)
    assert (tmp_path / "ev" / "evaluation.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "ev" / "evaluation.json").read_text())["baselines"] == res["baselines"]


def test_evaluate_refuses_a_map_for_another_station_count(tiny_run, tmp_path, capsys):
    path = tmp_path / "map.json"
    save_world_json(path, World.default(), n_stations=5)
    assert evaluate_main(["--run", str(tiny_run), "--map", str(path), "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: n_stations")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"extent_m": 10000, "emitter_m": [0, 0]}))
    assert evaluate_main(["--run", str(tiny_run), "--map", str(bad), "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "forbidden_radius_m" in err[0]


# ---------------------------------------------------------------------------------------
# THE RULE AS AN ACTION (EnvConfig.rule_action)
# ---------------------------------------------------------------------------------------
def test_always_taking_the_rule_action_is_sense_and_search():
    """A policy that always takes the rule action moves every station exactly as the
    sense-and-search baseline does, on the same starts and noise (same key): the same stations,
    bounds and estimates at every step; the features end with the rule's proposed move."""
    from dpdjax.baselines.adaptive import policy_rollout
    base = dataclasses.replace(PRESETS["general"].config.env, t_max=30)
    plain, guided = LocationEnv(base), LocationEnv(dataclasses.replace(base, rule_action=True))
    assert guided.config.n_actions == plain.config.n_actions + 1 == guided.rule_index + 1
    assert guided.config.agent_obs_size == plain.config.agent_obs_size + 2
    maps = EnvParams(world=heldout_worlds(8, **PRESETS["general"].config.map_kwargs))
    key = jax.random.PRNGKey(11)
    L = base.n_stations
    always = lambda m, o: (m, jnp.full((L,), guided.rule_index, jnp.int32))
    run = jax.jit(lambda w, k: (sense_and_search(plain, w, k, n_envs=8),
                                policy_rollout(guided, w, k, n_envs=8, init=lambda: 0, step=always)))
    rule, agents = run(maps, key)
    np.testing.assert_array_equal(agents.stations, rule.stations)
    np.testing.assert_array_equal(agents.bounds, rule.bounds)
    np.testing.assert_array_equal(agents.estimate_error, rule.estimate_error)
    assert float(np.abs(np.diff(np.asarray(rule.stations), axis=0)).max()) > 100.0  # the stations did move
    # the proposal in the observation is the move the rule action makes
    obs, state = guided.reset(jax.random.PRNGKey(1), jax.tree.map(lambda x: x[0], maps))
    moves = np.asarray(action_displacements(guided.config))
    np.testing.assert_allclose(np.asarray(obs.agents[:, -2:]) * max(base.distances),
                               moves[np.asarray(state.rule_actions)], atol=1e-3)


def test_rule_action_mixes_with_moves_and_names_its_field():
    """A move action is still that move with rule_action on (the rule's memory goes on from
    what it observes), and the option's errors name the field."""
    base = dataclasses.replace(PRESETS["general"].config.env, t_max=5)
    plain, guided = LocationEnv(base), LocationEnv(dataclasses.replace(base, rule_action=True))
    params = EnvParams(world=jax.tree.map(lambda x: x[0], heldout_worlds(1, **PRESETS["general"].config.map_kwargs)))
    k0, k1 = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    _, s_plain = plain.reset(k0, params)
    _, s_guided = guided.reset(k0, params)
    a = jnp.array([5, 0, 12], jnp.int32)
    o1, n1, r1, _, _ = plain.step(k1, s_plain, a, params)
    o2, n2, r2, _, _ = guided.step(k1, s_guided, a, params)
    np.testing.assert_array_equal(n1.stations, n2.stations)
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(o1.agents, o2.agents[:, :-2])
    mixed = guided.step(k1, s_guided, jnp.array([guided.rule_index, 0, 12], jnp.int32), params)[1]
    expect = guided.move(s_guided.stations, jnp.array([int(s_guided.rule_actions[0]), 0, 12]), params.world)
    np.testing.assert_array_equal(mixed.stations, expect)
    with pytest.raises(ValueError, match="rule_action"):
        EnvConfig(rule_action=1)
    with pytest.raises(ValueError, match="rule_action"):
        EnvConfig(n_stations=4, n_emitters=2, rule_action=True)


def test_rule_imitation_pulls_the_policy_onto_the_rule():
    """TrainConfig.rule_imitation: a cross-entropy toward the rule action. From the uniform
    initial policy (which takes the rule action with probability 1/34), a heavy weight puts
    the greedy policy on the rule at every decision within 4 updates; the term is reported
    (rule_ce, from log 34 down) and the field is checked and needs the rule action."""
    from dpdjax.config import HParams
    from dpdjax.train import GREEDY, make_train, rollout
    test = PRESETS["test"].config
    env = dataclasses.replace(PRESETS["general"].config.env, t_max=8, rule_action=True)
    config = dataclasses.replace(test, env=env, random_worlds=True, random_emitter=True, n_updates=4,
                                 chunk_updates=4, rule_imitation=20.0)
    runner, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(0), HParams(lr=0.03))
    ce = np.asarray(metrics["rule_ce"])
    assert ce[0] > 3.0 and ce[-1] < 0.05 and np.all(np.diff(ce) < 0), ce  # log 34 = 3.53 at the start
    parts = make_components(config)
    maps = EnvParams(world=heldout_worlds(8, **config.map_kwargs))
    traj = jax.jit(lambda p, w, k: rollout(parts, p, k, n_envs=8, mode=GREEDY, env_params=w))(
        runner.params, maps, jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(traj.actions), parts.env.rule_index)
    assert "rule_ce" not in jax.eval_shape(make_train(dataclasses.replace(config, rule_imitation=0.0)),
                                           jax.random.PRNGKey(0), HParams())[1]
    with pytest.raises(ValueError, match="rule_imitation"):
        dataclasses.replace(test, rule_imitation=1.0)  # no rule action in that environment
    with pytest.raises(ValueError, match="rule_imitation"):
        dataclasses.replace(config, rule_imitation=-0.5)


def test_rule_prior_starts_the_greedy_policy_on_the_rule():
    """TrainConfig.rule_prior: the actor's initial logit of the rule action, so the initial
    greedy policy is sense and search (the same stations at every step on the same key); the
    field is checked and needs the rule action."""
    from dpdjax.config import HParams
    from dpdjax.train import GREEDY, init_runner, rollout
    test = PRESETS["test"].config
    env = dataclasses.replace(PRESETS["general"].config.env, t_max=12, rule_action=True)
    config = dataclasses.replace(test, env=env, rule_prior=5.0, random_worlds=True, random_emitter=True)
    parts = make_components(config)
    runner = init_runner(parts, jax.random.PRNGKey(0), HParams())
    maps = EnvParams(world=heldout_worlds(4, **config.map_kwargs))
    key = jax.random.PRNGKey(8)
    agents = jax.jit(lambda p, w, k: rollout(parts, p, k, n_envs=4, mode=GREEDY, env_params=w))(runner.params, maps, key)
    rule = jax.jit(lambda w, k: sense_and_search(parts.env, w, k, n_envs=4))(maps, key)
    np.testing.assert_array_equal(np.asarray(agents.actions), parts.env.rule_index)
    np.testing.assert_array_equal(agents.stations, rule.stations)
    with pytest.raises(ValueError, match="rule_prior"):
        dataclasses.replace(test, rule_prior=5.0)  # no rule action in that environment
    with pytest.raises(ValueError, match="rule_prior"):
        dataclasses.replace(config, rule_prior=-1.0)
