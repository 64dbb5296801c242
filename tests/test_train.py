"""The jitted trainer: exact log-prob recomputation, no recompiles, determinism, vmap over seeds."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.cli import train_main
from dpdjax.config import PRESETS, HParams, TrainConfig, config_from_dict, config_to_dict
from dpdjax.env import EnvConfig
from dpdjax.runio import params_digest
from dpdjax.train import SAMPLE, forward_sequence, init_runner, make_chunk, make_components, make_train, rollout

TINY = TrainConfig(env=EnvConfig(t_max=5), n_envs=8, n_updates=2, n_epochs=1, n_minibatches=2, hidden=8,
                   message_dim=2, chunk_updates=1, eval_episodes=8)


def test_loss_recomputes_the_rollout_log_probs_exactly():
    parts = make_components(TINY)
    runner = init_runner(parts, jax.random.PRNGKey(0), HParams())
    traj = jax.jit(lambda p, k: rollout(parts, p, k, n_envs=8, mode=SAMPLE))(runner.params, jax.random.PRNGKey(1))
    logits, q, enc, msg = jax.jit(lambda p, t: forward_sequence(parts, p, t))(runner.params, traj)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), traj.actions[..., None], -1)[..., 0]
    np.testing.assert_allclose(logp, traj.log_probs, atol=1e-5)
    assert np.asarray(traj.first)[0].all() and not np.asarray(traj.first)[1:].any()


def test_second_call_of_the_jitted_update_does_not_recompile():
    parts = make_components(TINY)
    hp = HParams()
    runner = init_runner(parts, jax.random.PRNGKey(0), hp)
    chunk = make_chunk(TINY, 1)
    runner, _ = chunk(runner, hp)
    n = chunk._cache_size()
    runner, _ = chunk(runner, hp)
    runner, _ = chunk(runner, hp.replace(lr=5e-4))  # traced hyperparameters: no recompile either
    assert chunk._cache_size() == n == 1


def test_train_vmaps_over_seeds_same_seed_same_digest():
    """make_train vmapped over keys (one compile): a repeated seed gives the same parameters
    (params_digest), another seed other parameters; every metric has [seeds, n_updates]."""
    train = jax.jit(jax.vmap(make_train(TINY), in_axes=(0, None)))
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    runners, metrics = train(keys, HParams())
    assert metrics["final_bound"].shape == (3, TINY.n_updates)
    assert np.all(np.isfinite(np.asarray(metrics["td_loss"])))
    digests = [params_digest(jax.tree.map(lambda x: x[i], runners.params)) for i in range(3)]
    assert digests[0] == digests[1] != digests[2]


def test_naive_variant_sends_no_message():
    """The message slice of the agents' input: zero for naive agents; with messages, the vice
    stations read it and the central station (which sends it) does not."""
    from dpdjax.train import agent_inputs, broadcast_world
    env = make_components(TINY).env
    obs, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 8),
                                          broadcast_world(env.default_params().world, 8))
    start = TINY.env.agent_obs_size + TINY.env.n_stations
    msg = {}
    for comm in (False, True):
        parts = make_components(dataclasses.replace(TINY, comm=comm))
        x = agent_inputs(parts, obs, jnp.ones((8, TINY.message_dim)))
        msg[comm] = np.asarray(x[..., start:start + TINY.message_dim])  # [N, L, d]
    assert np.all(msg[False] == 0)
    c = TINY.env.central
    assert np.all(msg[True][:, c] == 0) and np.all(np.delete(msg[True], c, axis=1) == 1)


def test_smoke_preset_learns(tmp_path):
    """The README's smoke run: trains, checkpoints per chunk, and beats a random policy."""
    out = tmp_path / "smoke"
    assert train_main(["--preset", "smoke", "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    for field in ("final_bound_m", "random_bound_m", "initial_bound_m", "params_digest", "wall_time_s",
                  "env_steps", "config", "final_min_separation_m", "final_clumped_fraction"):
        assert field in s
    assert s["final_bound_m"] < 0.8 * s["random_bound_m"], s
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) >= 4  # several chunks
    assert (out / "learning_curve.png").stat().st_size > 10_000
    assert len(list((out / "checkpoints").iterdir())) >= 1
    # experiments.gap_sharing reads the run back and re-evaluates the same episodes
    from experiments import gap_sharing
    (row,) = gap_sharing.main(["--out", str(tmp_path / "gaps"), str(out)])["rows"]
    np.testing.assert_allclose(row["final_bound_m"], s["final_bound_m"], rtol=1e-6)
    np.testing.assert_allclose(row["shared_fraction"], s["final_clumped_fraction"], rtol=1e-6)
    assert row["episodes"] == 256 and (tmp_path / "gaps" / "gap_sharing.md").exists()


def test_min_separation_known_answer():
    from dpdjax.evaluation import CLUMP_M, clumped, min_separation
    st = np.array([[[0.0, 0.0], [3.0, 4.0], [10.0, 0.0]], [[0.0, 0.0], [0.0, 100.0], [100.0, 0.0]]])
    np.testing.assert_allclose(min_separation(st), [5.0, 100.0])
    # clumped: two stations closer than CLUMP_M; the second geometry's pairs sit just outside it
    far = np.array([[0.0, 0.0], [0.0, CLUMP_M * 1.01], [CLUMP_M * 1.01, 0.0]])
    np.testing.assert_array_equal(clumped(np.stack([st[0], far])), [True, False])


def test_largest_bearing_gap_known_answers():
    from dpdjax.evaluation import largest_bearing_gap
    emitter = np.array([100.0, -50.0])
    ring = lambda deg: emitter + 1000.0 * np.stack([np.cos(np.radians(deg)), np.sin(np.radians(deg))], -1)
    cases = {(0.0, 120.0, 240.0): 120.0, (10.0, 20.0, 30.0): 340.0, (170.0, -170.0, 0.0): 170.0,
             (45.0, 45.0, 45.0): 360.0, (0.0, 90.0, 180.0, 270.0): 90.0}
    for bearings, gap in cases.items():
        np.testing.assert_allclose(largest_bearing_gap(ring(np.array(bearings)), emitter), gap, atol=1e-9)
    # batched: a leading axis on both inputs
    both = np.stack([ring(np.array([0.0, 120.0, 240.0])), ring(np.array([10.0, 20.0, 30.0]))])
    np.testing.assert_allclose(largest_bearing_gap(both, np.stack([emitter, emitter])), [120.0, 340.0], atol=1e-9)


def test_cli_rejects_bad_input(tmp_path, capsys):
    assert train_main(["--preset", "nope", "--out", str(tmp_path / "x")]) == 2
    assert train_main(["--preset", "smoke", "--out", str(tmp_path / "y"), "--resume"]) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize("vice_ids", [False, True])
def test_vice_stations_are_interchangeable_without_ids(vice_ids):
    """vice_ids=False: swapping two vice stations' observations swaps their policies and
    values exactly (one vice policy); with ids the outputs depend on which station is which."""
    from dpdjax.env import Observation
    from dpdjax.train import init_carry, network_step
    cfg = dataclasses.replace(TINY, vice_ids=vice_ids)
    parts = make_components(cfg)
    params = init_runner(parts, jax.random.PRNGKey(0), HParams()).params
    L, F = cfg.env.n_stations, cfg.env.agent_obs_size
    agents = jax.random.normal(jax.random.PRNGKey(1), (4, L, F))
    obs = Observation(agents=agents, central=jax.random.normal(jax.random.PRNGKey(2), (4, cfg.env.central_obs_size)))
    swap = jnp.array([0, 2, 1])
    obs_swapped = Observation(agents=agents[:, swap], central=obs.central)
    first, eps = jnp.ones((4,), bool), jnp.zeros((4, cfg.message_dim))
    _, logits, q, _, _ = network_step(parts, params, init_carry(cfg, 4), obs, first, eps)
    _, logits_s, q_s, _, _ = network_step(parts, params, init_carry(cfg, 4), obs_swapped, first, eps)
    same = np.allclose(logits_s[:, 1:], logits[:, swap][:, 1:], atol=1e-6) and \
        np.allclose(q_s[:, 1:], q[:, swap][:, 1:], atol=1e-6)
    assert same == (not vice_ids)


def test_every_preset_round_trips_through_its_json_form():
    """Each preset's config survives its JSON form (what --resume compares; that a run records
    its preset's config and HParams: tests/test_reliability.py)."""
    for name, preset in PRESETS.items():
        d = json.loads(json.dumps(config_to_dict(preset.config)))
        assert config_from_dict(d) == preset.config, name
    with pytest.raises(ValueError, match="unknown fields"):
        config_from_dict(dict(config_to_dict(PRESETS["test"].config), bogus=1))


def _shaped(shaping, bounds, b0, gamma):
    """learning_rewards of one episode with bounds B_1..B_T after each step from B_0."""
    from types import SimpleNamespace

    from dpdjax.train import learning_rewards
    parts = make_components(dataclasses.replace(TINY, shaping=shaping))
    b = jnp.asarray(bounds, jnp.float32)[:, None]
    prev = jnp.concatenate([jnp.full((1, 1), b0, jnp.float32), b[:-1]])
    T = b.shape[0]
    traj = SimpleNamespace(rewards=-jnp.log10(b), bounds=b, prev_bounds=prev,
                           dones=(jnp.arange(T) == T - 1)[:, None])
    return np.asarray(learning_rewards(parts, traj, HParams(gamma=gamma)))[:, 0]


def test_exact_shaping_hand_computed_episode():
    """B_0 = 10, B_1 = 5, B_2 = 2 m, gamma = 0.5: Phi = -2 log10 B, Phi(terminal) = 0.
    r'_0 = r_0 + gamma Phi(s_1) - Phi(s_0) = -log10 5 - log10 5 + 2 = 2 - 2 log10 5;
    r'_1 = r_1 + 0 - Phi(s_1) = -log10 2 + 2 log10 5."""
    got = _shaped("exact", [5.0, 2.0], 10.0, 0.5)
    np.testing.assert_allclose(got, [2 - 2 * np.log10(5), -np.log10(2) + 2 * np.log10(5)], rtol=1e-5)


@pytest.mark.parametrize("shaping, keeps_ranking", [("exact", True), ("none", True), ("terminal_bonus", False)])
def test_shaping_ranks_every_pair_of_policies_as_the_environment(shaping, keeps_ranking):
    """An enumerable example: every deterministic policy of a 3-step episode is a sequence of
    bounds (4 values per step, 64 policies) from the same start. Exact shaping shifts every
    discounted return by the same -Phi(s_0), so it ranks every pair alike; the former
    terminal-bonus variant does not."""
    import itertools
    gamma, b0, T = 0.9, 30.0, 3
    policies = list(itertools.product([1.5, 3.0, 8.0, 20.0], repeat=T))
    disc = gamma ** np.arange(T)
    env_ret = np.array([np.sum(disc * -np.log10(p)) for p in policies])
    learn_ret = np.array([np.sum(disc * _shaped(shaping, p, b0, gamma)) for p in policies])
    same = np.sign(env_ret[:, None] - env_ret[None]) == np.sign(learn_ret[:, None] - learn_ret[None])
    close = np.abs(env_ret[:, None] - env_ret[None]) < 1e-5  # ties in float32
    assert bool(np.all(same | close)) == keeps_ranking
    if shaping == "exact":
        np.testing.assert_allclose(learn_ret, env_ret + np.log10(b0) / (1 - gamma), rtol=1e-5)


def test_every_update_reports_to_the_host_without_changing_results():
    """make_chunk(report=...) calls back once per update with that update's count and metrics
    (what the progress bar shows), and the run's parameters and metrics are unchanged (the
    plain chunk of one update is the program the no-recompile test above compiles)."""
    seen = []
    hp = HParams()
    plain, reported = make_chunk(TINY, 1), make_chunk(TINY, 1, report=lambda u, b, r: seen.append((int(u), float(b))))
    r_plain = r_rep = init_runner(make_components(TINY), jax.random.PRNGKey(0), hp)
    bounds = []
    for _ in range(3):
        r_plain, _ = plain(r_plain, hp)
        r_rep, m = reported(r_rep, hp)
        bounds.append(float(m["final_bound"][0]))
    jax.effects_barrier()
    assert params_digest(r_plain.params) == params_digest(r_rep.params)
    assert sorted(u for u, _ in seen) == [1, 2, 3]
    np.testing.assert_allclose([b for _, b in sorted(seen)], bounds, rtol=1e-6)


def test_parameter_average_is_the_exponential_moving_average_and_leaves_training_alone(tmp_path):
    """``param_average`` = rho keeps avg <- rho avg + (1 - rho) params after every update,
    starting from the initial parameters; the training parameters, the optimiser and the
    metrics are those of the same run without it; ``policy`` is the average; a checkpoint
    restores it."""
    from dpdjax.runio import checkpoint_manager, restore_latest, save_checkpoint
    rho = 0.7
    avg_cfg = dataclasses.replace(TINY, param_average=rho)
    hp = HParams()
    plain = init_runner(make_components(TINY), jax.random.PRNGKey(0), hp)
    avg = init_runner(make_components(avg_cfg), jax.random.PRNGKey(0), hp)
    assert plain.average is None and plain.policy is plain.params
    def close(a, b, **kw):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, **kw), a, b)
    close(avg.average, avg.params, rtol=0, atol=0)
    expected = avg.params
    step_plain, step_avg = make_chunk(TINY, 1), make_chunk(avg_cfg, 1)
    for _ in range(3):
        plain, m_plain = step_plain(plain, hp)
        avg, m_avg = step_avg(avg, hp)
        close(avg.params, plain.params, rtol=1e-6, atol=1e-7)
        close(m_avg, m_plain, rtol=1e-5, atol=1e-6)
        expected = jax.tree.map(lambda e, p: rho * e + (1 - rho) * p, expected, avg.params)
        close(avg.average, expected, rtol=1e-5, atol=1e-7)
    assert avg.policy is avg.average
    moved = jax.tree.map(lambda a, p: float(jnp.max(jnp.abs(a - p))), avg.average, avg.params)
    assert max(jax.tree.leaves(moved)) > 0  # the average lags the parameters
    manager = checkpoint_manager(tmp_path / "ckpt")
    save_checkpoint(manager, 3, avg)
    step, restored = restore_latest(manager, init_runner(make_components(avg_cfg), jax.random.PRNGKey(1), hp))
    assert step == 3
    close(restored.average, avg.average, rtol=0, atol=0)


@pytest.mark.parametrize("value", [1.0, -0.1, True, "0.9"])
def test_parameter_average_is_checked(value):
    with pytest.raises(ValueError, match="param_average"):
        dataclasses.replace(TINY, param_average=value)


def _decay_trunk(decay: TrainConfig, const: TrainConfig, hp: HParams):
    """Both configurations from PRNGKey(0) through updates 0, 1, 2 (a decay from half of 4
    updates has factor 1 there), checked bit-equal after each; returns the two runners and
    their one-update chunks."""
    a = init_runner(make_components(decay), jax.random.PRNGKey(0), hp)
    b = init_runner(make_components(const), jax.random.PRNGKey(0), hp)
    step_a, step_b = make_chunk(decay, 1), make_chunk(const, 1)
    for _ in range(3):
        a, _ = step_a(a, hp)
        b, _ = step_b(b, hp)
        jax.tree.map(lambda x, y: np.testing.assert_array_equal(x, y), a.params, b.params)
    return a, b, step_a, step_b


def test_learning_rate_decay_is_constant_then_linear_and_scales_the_adam_step():
    """``lr_decay_start``: the factor is 1 up to the start, then linear to 1 / (N - start) at the
    last update; the updates before the decay are the constant rate's, and an update in the
    decay moves the parameters by exactly the factor times the constant rate's Adam step."""
    from dpdjax.train import lr_factor
    cfg10 = dataclasses.replace(TINY, n_updates=10, lr_decay_start=0.5)
    np.testing.assert_allclose([float(lr_factor(cfg10, jnp.int32(u))) for u in range(12)],
                               [1, 1, 1, 1, 1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0], rtol=1e-6)
    assert lr_factor(TINY, jnp.int32(5)) == 1.0  # the default: constant, no traced factor
    # one Adam step per update, so the step taken is the rate times a function of the gradient
    decay = dataclasses.replace(TINY, n_updates=4, n_minibatches=1, lr_decay_start=0.5)
    const = dataclasses.replace(decay, lr_decay_start=1.0)
    hp = HParams()
    a, b, step_a, step_b = _decay_trunk(decay, const, hp)
    a4, _ = step_a(a, hp)  # update 3: factor (4 - 3) / (4 - 2) = 0.5
    b4, _ = step_b(b, hp)
    step = lambda new, old: jnp.concatenate([jnp.ravel(n - o) for n, o in
                                             zip(jax.tree.leaves(new), jax.tree.leaves(old))])
    da, db = step(a4.params, a.params), step(b4.params, b.params)
    scale = max(1.0, max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(a.params)))
    assert float(jnp.max(jnp.abs(db))) > 1e-4  # a real step, so the check below can fail
    # equal up to the float32 rounding of params +- step (a few ulps of the largest parameter)
    np.testing.assert_allclose(da, 0.5 * db, rtol=0, atol=4 * np.finfo(np.float32).eps * scale)


@pytest.mark.parametrize("value", [1.5, -0.1, True, "0.5"])
def test_learning_rate_decay_is_checked(value):
    with pytest.raises(ValueError, match="lr_decay_start"):
        dataclasses.replace(TINY, lr_decay_start=value)


def test_entropy_decay_is_the_constant_bonus_scaled_by_the_schedule():
    """``ent_decay_start``: the factor follows the learning rate's schedule; the updates before
    the decay are the constant bonus's bit for bit, and an update in the decay is the constant
    configuration's update at ``ent_coef`` times the factor (and differs from the undecayed one)."""
    from dpdjax.train import ent_factor
    cfg10 = dataclasses.replace(TINY, n_updates=10, ent_decay_start=0.5)
    np.testing.assert_allclose([float(ent_factor(cfg10, jnp.int32(u))) for u in range(12)],
                               [1, 1, 1, 1, 1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0], rtol=1e-6)
    assert ent_factor(TINY, jnp.int32(5)) == 1.0
    decay = dataclasses.replace(TINY, n_updates=4, ent_decay_start=0.5)
    const = dataclasses.replace(decay, ent_decay_start=1.0)
    hp = HParams(ent_coef=5.0)  # a bonus that dominates the actor's gradient: halving it shows
    a, b, step_a, step_b = _decay_trunk(decay, const, hp)
    a4, _ = step_a(a, hp)  # update 3: factor 0.5
    half, _ = step_b(b, hp.replace(ent_coef=2.5))
    full, _ = step_b(b, hp)
    dist = lambda p, q: max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(p), jax.tree.leaves(q)))
    tol = 4 * np.finfo(np.float32).eps * max(1.0, max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(b.params)))
    assert dist(a4.params, half.params) <= tol
    assert dist(a4.params, full.params) > 10 * tol  # the decay changed the update (by ~40 tol)


@pytest.mark.parametrize("value", [1.5, -0.1, True, "0.5"])
def test_entropy_decay_is_checked(value):
    with pytest.raises(ValueError, match="ent_decay_start"):
        dataclasses.replace(TINY, ent_decay_start=value)
