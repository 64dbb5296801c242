"""The jitted trainer: exact log-prob recomputation, no recompiles, determinism, vmap over seeds."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax.cli import params_digest, train_main
from dpdjax.env import EnvConfig
from dpdjax.train import (HParams, SAMPLE, TrainConfig, forward_sequence, init_runner, make_chunk,
                          make_learner, make_train, rollout)

TINY = TrainConfig(env=EnvConfig(t_max=5), n_envs=8, n_updates=2, n_epochs=1, n_minibatches=2, hidden=8,
                   message_dim=2, chunk_updates=1, eval_episodes=8)


def test_loss_recomputes_the_rollout_log_probs_exactly():
    learner = make_learner(TINY)
    runner = init_runner(learner, jax.random.PRNGKey(0), HParams())
    traj = jax.jit(lambda p, k: rollout(learner, p, k, n_envs=8, mode=SAMPLE))(runner.params, jax.random.PRNGKey(1))
    logits, q, enc, msg = jax.jit(lambda p, t: forward_sequence(learner, p, t))(runner.params, traj)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), traj.actions[..., None], -1)[..., 0]
    np.testing.assert_allclose(logp, traj.log_probs, atol=1e-5)
    assert np.asarray(traj.first)[0].all() and not np.asarray(traj.first)[1:].any()


def test_second_call_of_the_jitted_update_does_not_recompile():
    learner = make_learner(TINY)
    hp = HParams()
    runner = init_runner(learner, jax.random.PRNGKey(0), hp)
    chunk = make_chunk(TINY, 1)
    runner, _ = chunk(runner, hp)
    n = chunk._cache_size()
    runner, _ = chunk(runner, hp)
    runner, _ = chunk(runner, hp.replace(lr=5e-4))  # traced hyperparameters: no recompile either
    assert chunk._cache_size() == n == 1


def test_same_seed_same_digest_and_seeds_differ():
    train = jax.jit(make_train(TINY))
    a, _ = train(jax.random.PRNGKey(3))
    b, _ = train(jax.random.PRNGKey(3))
    c, _ = train(jax.random.PRNGKey(4))
    assert params_digest(a.params) == params_digest(b.params)
    assert params_digest(a.params) != params_digest(c.params)


def test_train_vmaps_over_seeds():
    train = jax.jit(jax.vmap(make_train(TINY), in_axes=(0, None)))
    runners, metrics = train(jax.random.split(jax.random.PRNGKey(0), 2), HParams())
    assert metrics["final_bound"].shape == (2, TINY.n_updates)
    assert np.all(np.isfinite(np.asarray(metrics["td_loss"])))
    leaf = jax.tree.leaves(runners.params)[0]
    assert leaf.shape[0] == 2 and not np.allclose(leaf[0], leaf[1])


def test_naive_variant_sends_no_message():
    cfg = dataclasses.replace(TINY, comm=False)
    learner = make_learner(cfg)
    runner = init_runner(learner, jax.random.PRNGKey(0), HParams())
    traj = rollout(learner, runner.params, jax.random.PRNGKey(1), n_envs=8)
    from dpdjax.train import agent_inputs
    x = agent_inputs(learner, jax.tree.map(lambda v: v[0], traj.obs), jnp.ones((8, cfg.message_dim)))
    start = cfg.env.agent_obs_size + cfg.env.n_stations
    assert np.all(np.asarray(x[..., start:start + cfg.message_dim]) == 0)


def test_smoke_preset_learns(tmp_path):
    """The README's smoke run: trains, checkpoints per chunk, and beats a random policy."""
    out = tmp_path / "smoke"
    assert train_main(["--preset", "smoke", "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    for field in ("final_bound_m", "random_bound_m", "initial_bound_m", "params_digest", "wall_time_s",
                  "env_steps", "config"):
        assert field in s
    assert s["final_bound_m"] < 0.8 * s["random_bound_m"], s
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) >= 4  # several chunks
    assert (out / "learning_curve.png").stat().st_size > 10_000
    assert len(list((out / "checkpoints").iterdir())) >= 1


def test_cli_rejects_bad_input(tmp_path, capsys):
    assert train_main(["--preset", "nope", "--out", str(tmp_path / "x")]) == 2
    assert train_main(["--preset", "smoke", "--out", str(tmp_path / "y"), "--resume"]) == 2
    assert "--resume" in capsys.readouterr().err
