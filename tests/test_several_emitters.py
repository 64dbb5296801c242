"""Several emitters in the world, the environment, the baselines and the experiment (the
paper's H-transmitter model beyond physics): the default maps, the forbidden discs, the reward
as the combined bound, the known optimum of far-apart emitters, and the quick experiment."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.baselines.common import emitter_bounds_of, geometry_bound
from dpdjax.baselines.evolution import optimize_ga, optimize_pso
from dpdjax.baselines.gradient import analytic_optimum_bound, optimize_geometry
from dpdjax.baselines.static import circle_geometry
from dpdjax.config import PRESETS, TrainConfig
from dpdjax.crlb import combine_bounds, error_bound, error_bounds_multi
from dpdjax.env import EnvConfig, EnvParams, LocationEnv
from dpdjax.physics import (DEFAULT_EXTRA_EMITTERS, MultiScenario, World, waveform_gram)


def test_default_worlds_hold_the_documented_emitters():
    one = World.default(1)
    assert one.n_emitters == 1 and one.extra_emitters is None
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(World.default())):
        np.testing.assert_array_equal(a, b)
    for H in (2, 3):
        w = World.default(H)
        assert w.n_emitters == H and w.waveforms.shape == (H, 32, 8)
        np.testing.assert_allclose(w.emitters, np.concatenate([[[0.0, 0.0]], DEFAULT_EXTRA_EMITTERS[:H - 1]]))
        np.testing.assert_array_equal(w.waveforms[0], one.waveform)  # the first keeps its waveform
        corr = np.asarray(waveform_gram(w.waveforms)) / 8  # [J, H, H]: unit diagonal, 0.5 elsewhere, every bin
        np.testing.assert_allclose(corr, np.broadcast_to(0.5 * np.eye(H) + 0.5, corr.shape), atol=2e-6)
    with pytest.raises(ValueError, match="^n_emitters"):
        World.default(4)
    with pytest.raises(ValueError, match="^extra_emitters.*apart"):
        World.default().with_emitters([(1500.0, 0.0)])
    with pytest.raises(ValueError, match="^extra_emitters.*inside the map"):
        World.default().with_emitters([(6000.0, 0.0)])
    with pytest.raises(ValueError, match="^random_emitter"):
        World.random(jax.random.PRNGKey(0), random_emitter=True, base=World.default(2))


def test_every_forbidden_disc_is_a_constraint_and_h1_lifts_exactly():
    w = World.default(3)
    pts = jax.random.uniform(jax.random.PRNGKey(0), (400, 2), minval=-5000.0, maxval=5000.0)
    pts = jnp.concatenate([pts, w.emitters + 10.0, w.emitters[1:] + jnp.array([[300.0, -400.0]])])

    @jax.jit
    def run(w, pts):
        p = w.project(pts)
        d = jnp.linalg.norm(p[:, None] - w.emitters[None], axis=-1)
        return p, w.feasible(p), w.feasible(pts), d

    p, ok, was_ok, d = map(np.asarray, run(w, pts))
    assert ok.all() and d.min() >= w.forbidden_radius * (1 - 1e-6)
    np.testing.assert_array_equal(p[was_ok], np.asarray(pts)[was_ok])  # feasible points stay
    # a point 500 m from the second emitter lands on that emitter's disc, along the same bearing
    np.testing.assert_allclose(d[-2, 1], w.forbidden_radius, rtol=1e-5)
    # H = 1: the multi-emitter scenario of the world is the lift of its scenario
    st = jnp.array([[2000.0, 500.0], [-1500.0, 1800.0], [300.0, -2500.0]])
    one = World.default()
    ms, lift = one.multi_scenario(st), MultiScenario.from_scenario(one.scenario(st))
    for a, b in zip(jax.tree.leaves(ms), jax.tree.leaves(lift)):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_config_names_the_field_for_several_emitters():
    for kwargs, field in [(dict(n_emitters=0), "n_emitters"), (dict(n_emitters=2, system="aoa"), "system"),
                          (dict(n_emitters=2, measured_rise=True), "measured_rise"),
                          (dict(emitter_reward="best"), "emitter_reward")]:
        with pytest.raises(ValueError, match=f"^{field}"):
            EnvConfig(**kwargs)
    with pytest.raises(ValueError, match="^random_worlds"):
        TrainConfig(env=EnvConfig(n_emitters=2), random_worlds=True)
    with pytest.raises(ValueError, match="^n_emitters"):  # the world must hold the configured emitters
        LocationEnv(EnvConfig(n_emitters=2)).reset(jax.random.PRNGKey(0), EnvParams(world=World.default()))
    c = PRESETS["paper_h2"].config
    assert c.env.n_stations == 4 and c.env.n_emitters == 2 and c.env.emitter_reward == "mean"
    assert dataclasses.replace(c.env, n_stations=3, n_emitters=1) == PRESETS["paper"].config.env
    assert c.env.agent_obs_size == 9 and c.env.central_obs_size == 4 * 9 + 4


@pytest.mark.parametrize("objective", ["mean", "worst"])
def test_reward_is_the_combined_bound_and_the_estimates_find_both(objective):
    """r_t = -mean_h log10 B_h ("mean") or -max_h log10 B_h ("worst") of the geometry after each
    move, B_h the per-emitter bounds of the joint CRLB; at reset the central station's estimate
    of each emitter lies within a few of that emitter's bounds."""
    cfg = EnvConfig(n_stations=4, n_emitters=2, t_max=4, emitter_reward=objective)
    env = LocationEnv(cfg)
    params = env.default_params()
    world = params.world

    @jax.jit
    def episode(key):
        obs0, s = env.reset(key, params)
        start_bounds = error_bounds_multi(world.multi_scenario(s.stations))
        out = []
        for t in range(3):
            a = jax.random.randint(jax.random.fold_in(key, t), (4,), 0, cfg.n_actions)
            obs, s, r, done, info = env.step(jax.random.fold_in(key, 10 + t), s, a, params)
            out.append((r, error_bounds_multi(world.multi_scenario(s.stations)), info["emitter_bounds"], s.bound))
        return obs0, start_bounds, out

    for k in range(2):
        obs0, b0, out = episode(jax.random.PRNGKey(k))
        assert obs0.agents.shape == (4, cfg.agent_obs_size) and obs0.central.shape == (cfg.central_obs_size,)
        err = np.linalg.norm(np.asarray(obs0.central[-4:]).reshape(2, 2) * world.half_extent
                             - np.asarray(world.emitters), axis=-1)
        assert np.all(err < 5 * np.asarray(b0)), (err, b0)
        for r, b, b_info, combined in out:
            logs = np.log10(np.asarray(b, np.float64))
            expect = -logs.mean() if objective == "mean" else -logs.max()
            np.testing.assert_allclose(float(r), expect, rtol=1e-5)
            np.testing.assert_allclose(b_info, b, rtol=1e-6)
            np.testing.assert_allclose(float(combined), 10 ** -expect, rtol=1e-5)
    np.testing.assert_allclose(combine_bounds(jnp.array([2.0, 8.0])), 4.0, rtol=1e-6)
    np.testing.assert_allclose(combine_bounds(jnp.array([2.0, 8.0]), "worst"), 8.0)


def test_far_apart_emitters_reproduce_each_single_emitter_optimum():
    """Closed form: two emitters 6 km apart in free space, six stations, single-element arrays
    (range information only, so the arrays' orientation does not matter): the optimum puts three
    stations on each forbidden circle, balanced, and each emitter's bound is the single-emitter
    optimum B*(3) = 2 / sqrt(3 eta(R) B) (dpdjax.baselines.gradient), up to the few per cent the
    other emitter's far stations add (waveforms correlated at 0.5)."""
    single = World.free_space(n_elements=1)
    world = World.free_space(emitter=(-3000.0, 0.0), n_elements=1).with_emitters([(3000.0, 0.0)])
    res = optimize_geometry(world, jax.random.PRNGKey(0), n_stations=6, n_starts=128, steps=400)
    bstar = float(analytic_optimum_bound(single, 3))
    per_emitter = np.asarray(emitter_bounds_of(world, res.stations))
    assert np.all((per_emitter > 0.95 * bstar) & (per_emitter <= bstar * 1.001)), (per_emitter, bstar)
    d = np.linalg.norm(np.asarray(res.stations)[:, None] - np.asarray(world.emitters)[None], axis=-1)
    np.testing.assert_array_equal((d < 1.1 * world.forbidden_radius).sum(0), [3, 3])
    # a station near one emitter alone is worth what it is in that emitter's single world
    one = World.free_space(emitter=(-3000.0, 0.0), n_elements=1)
    near = np.asarray(res.stations)[d[:, 0] < 1.1 * world.forbidden_radius]
    assert float(error_bound(one.scenario(jnp.asarray(near)))) == pytest.approx(bstar, rel=0.01)


def test_baselines_take_the_objective_of_several_emitters():
    world = World.default(2)
    circ = circle_geometry(world, n_stations=4)
    centre = np.asarray(world.emitters).mean(0)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(circ.stations) - centre, axis=-1),
                               1750.0 + world.forbidden_radius * 1.001, rtol=1e-5)
    assert bool(world.feasible(circ.stations).all())
    runs = {obj: optimize_geometry(world, jax.random.PRNGKey(2), n_stations=4, n_starts=64, steps=400, objective=obj)
            for obj in ("mean", "worst")}
    for obj, r in runs.items():  # each run reports its own objective and beats the circle rule at it
        b = np.asarray(emitter_bounds_of(world, r.stations), np.float64)
        combined = np.exp(np.log(b).mean()) if obj == "mean" else b.max()
        np.testing.assert_allclose(float(r.bound), combined, rtol=1e-5)
        assert combined < float(circle_geometry(world, n_stations=4, objective=obj).bound)
    # the minimax geometry balances the two emitters (at its optimum neither can improve alone)
    b = np.asarray(emitter_bounds_of(world, runs["worst"].stations))
    assert b.max() / b.min() < 1.02, b
    for fn in (optimize_ga, optimize_pso):
        r = fn(world.empirical(), jax.random.PRNGKey(2), n_stations=4, population=16, generations=20)
        assert bool(world.feasible(r.stations).all())
        np.testing.assert_allclose(r.bound, geometry_bound(world.empirical(), r.stations), rtol=1e-5)


def test_multi_emitter_experiment_quick(tmp_path):
    from experiments import multi_emitter
    res = multi_emitter.main(["--preset", "quick", "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "c")])
    saved = json.loads((tmp_path / "out" / "multi_emitter.json").read_text())
    assert (tmp_path / "out" / "multi_emitter.png").exists() and (tmp_path / "out" / "multi_emitter.md").exists()
    m = saved["methods"]
    for name in (multi_emitter.AGENTS, multi_emitter.NAIVE, multi_emitter.AGENTS + multi_emitter.SAMPLED,
                 multi_emitter.NAIVE + multi_emitter.SAMPLED, "gradient (true world, oracle)", "GA (empirical)",
                 "PSO (empirical)", "circle rule", multi_emitter.RANDOM_POLICY):
        assert len(m[name]["emitters_m"]) == 2 and np.isfinite(m[name]["combined_m"]["mean"])
    assert m[multi_emitter.AGENTS]["n"] == 2 and saved["messages_vs_naive"]["n_a"] == 2
    # the trade-off: each emitter's own geometry is the better one for it
    t = saved["tradeoff"]
    assert t["for emitter 1 alone"]["emitters_m"][0] < t["for emitter 2 alone"]["emitters_m"][0]
    assert t["for emitter 2 alone"]["emitters_m"][1] < t["for emitter 1 alone"]["emitters_m"][1]
    assert res["n_emitters"] == 2


def test_map_files_carry_several_emitters(tmp_path):
    from dpdjax.errors import UsageError
    from dpdjax.evaluation import _map_for
    from dpdjax.maps import save_world_json
    path = tmp_path / "h2.json"
    save_world_json(path, World.default(2), n_stations=4)
    back = World.from_file(path)
    np.testing.assert_allclose(back.emitters, World.default(2).emitters)
    np.testing.assert_allclose(back.waveforms, World.default(2).waveforms, atol=1e-6)
    assert _map_for(PRESETS["paper_h2"].config, path).n_emitters == 2
    with pytest.raises(UsageError, match="^n_emitters"):  # a run for one emitter refuses it
        _map_for(dataclasses.replace(PRESETS["paper"].config, env=dataclasses.replace(
            PRESETS["paper"].config.env, n_stations=4)), path)
    d = json.loads(path.read_text())
    for field, value, pattern in [("extra_emitters_m", [[1500.0, 0.0]], "extra_emitters_m: .*apart"),
                                  ("extra_emitters_m", [[1.0]], r"extra_emitters_m\[0\]"),
                                  ("emitter_correlation", 1.5, "emitter_correlation")]:
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(dict(d, **{field: value})))
        with pytest.raises(UsageError, match=f"^{bad}: {pattern}"):
            World.from_file(bad)
