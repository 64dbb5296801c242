"""The critic's truth features (asymmetric actor-critic, ``TrainConfig.critic_truth``):
known values and derivatives against finite differences, and the actor blind to them."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpdjax import privileged
from dpdjax.config import PRESETS, TrainConfig
from dpdjax.env import EnvConfig, LocationEnv
from dpdjax.physics import World


def test_truth_features_match_the_world_and_finite_differences(x64):
    env = LocationEnv(EnvConfig())
    world = World.random(jax.random.PRNGKey(5), random_emitter=True)
    stations = jnp.array([[3000.0, 1000.0], [-2500.0, 2000.0], [100.0, -4000.0]])
    feats = np.asarray(jax.jit(lambda st: privileged.critic_truth(env, world, st))(stations))
    assert feats.shape == (3, privileged.SIZE)
    log_b = lambda st: float(jnp.log10(jnp.minimum(env.true_bound(world, st, env.truth(world, st)),
                                                   env.config.bound_cap)))
    h = 1e-2  # m
    for l in range(3):
        for axis in range(2):
            e = jnp.zeros_like(stations).at[l, axis].set(h)
            fd_b = (log_b(stations + e) - log_b(stations - e)) / (2 * h) * privileged.STEP_M
            fd_rise = float((world.noise_db(stations[l] + e[l]) - world.noise_db(stations[l] - e[l])) / (2 * h)
                            / 20.0 * privileged.STEP_M)
            np.testing.assert_allclose(feats[l, axis], fd_b, rtol=1e-4, atol=1e-8)
            np.testing.assert_allclose(feats[l, 4 + axis], fd_rise, rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(feats[:, 2], log_b(stations), rtol=1e-10)
    np.testing.assert_allclose(feats[:, 3], np.asarray(world.noise_db(stations)) / 20.0, rtol=1e-10)
    np.testing.assert_allclose(feats[:, 6:8], (np.asarray(world.emitter) - np.asarray(stations)) / world.half_extent,
                               rtol=1e-10)


def test_only_the_critic_reads_the_truth():
    """With critic_truth, changing the truth features of a stored rollout changes the critic's
    Q and nothing the actor or the encoder computes; the rollout stores them."""
    from dpdjax.train import forward_sequence, init_params, make_components, rollout
    p = PRESETS["general_quick"]
    cfg = dataclasses.replace(p.config, critic_truth=True)
    parts = make_components(cfg)
    params = init_params(parts, jax.random.PRNGKey(0))
    traj = jax.jit(lambda k: rollout(parts, params, k, n_envs=4))(jax.random.PRNGKey(1))
    T, L = cfg.env.t_max, cfg.env.n_stations
    assert traj.truth.shape == (T, 4, L, privileged.SIZE)
    assert np.all(np.isfinite(np.asarray(traj.truth)))
    # the stored features are those of the state each observation was made in
    first = jax.vmap(lambda w, st: privileged.critic_truth(parts.env, w, st))(
        traj_worlds(parts, jax.random.PRNGKey(1), 4), traj.stations[0])
    np.testing.assert_allclose(traj.truth[1], first, rtol=1e-5, atol=1e-6)
    run = jax.jit(lambda t: forward_sequence(parts, params, t))
    logits, q, enc, msg = run(traj)
    logits2, q2, enc2, msg2 = run(traj.replace(truth=traj.truth + 1.0))
    for a, b in ((logits, logits2), (enc, enc2), (msg, msg2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.max(jnp.abs(q - q2))) > 1e-4
    # without storing them (evaluations: no critic runs) the same episode, truth None
    bare = jax.jit(lambda k: rollout(parts, params, k, n_envs=4, store_truth=False))(jax.random.PRNGKey(1))
    assert bare.truth is None
    np.testing.assert_array_equal(np.asarray(bare.actions), np.asarray(traj.actions))
    np.testing.assert_array_equal(np.asarray(bare.bounds), np.asarray(traj.bounds))


def traj_worlds(parts, key, n):
    """The worlds ``rollout(parts, _, key, n_envs=n)`` drew (its first split)."""
    from dpdjax.train import sample_env_params
    return sample_env_params(parts, jax.random.split(key, 3)[0], n).world


def test_critic_truth_needs_a_bool_and_features():
    with pytest.raises(ValueError, match="^critic_truth"):
        TrainConfig(critic_truth=1)
    from dpdjax.train import init_carry, init_params, make_components, network_step
    cfg = dataclasses.replace(PRESETS["general_quick"].config, critic_truth=True)
    parts = make_components(cfg)
    params = init_params(parts, jax.random.PRNGKey(0))
    obs, _ = jax.vmap(parts.env.reset)(jax.random.split(jax.random.PRNGKey(1), 2),
                                       jax.tree.map(lambda x: jnp.stack([x, x]), parts.env.default_params()))
    with pytest.raises(ValueError, match="^truth"):
        network_step(parts, params, init_carry(cfg, 2), obs, jnp.ones(2, bool), jnp.zeros((2, cfg.message_dim)))
