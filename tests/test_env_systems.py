"""The environment and trainer in every location system (EnvConfig.system): the reward is the
system's bound, the central station finds the emitter with the system's estimator, nothing is
read of the truth, the aoa covariance draw has the law of the synthesized snapshots, and the
training command trains each system end to end."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from dpdjax import systems
from dpdjax.env import EnvConfig, LocationEnv, known_scenario
from dpdjax.physics import World

NEW_SYSTEMS = ("dpd_unknown_t0", "aoa")
GOOD = jnp.array([[2800.0, 1500.0], [-2600.0, 1800.0], [300.0, -3200.0]])  # a ring around the emitter


def test_bad_system_names_the_field():
    with pytest.raises(ValueError, match="^system"):
        EnvConfig(system="tdoa")


def test_sampled_aoa_covariance_matches_synthesized_in_distribution(x64):
    """The Bartlett draw of the sample covariance against the covariance of synthesized
    snapshots (4000 draws each): entry means and variances, and the noise estimate's law (KS)."""
    sc = World.default().scenario(GOOD)
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    n = sc.n_bins * sc.n_snapshots

    def from_snapshots(k):
        z = systems.synthesize_aoa(k, sc)
        return jnp.einsum("lnm,lnk->lmk", z, jnp.conj(z)) / n

    c_syn = jax.jit(jax.vmap(from_snapshots))(keys)
    c_dir = jax.jit(jax.vmap(lambda k: systems.sample_covariance_aoa(k, sc)))(keys)
    np.testing.assert_allclose(c_dir.mean(0), systems.aoa_covariance(sc), atol=4 * float(jnp.sqrt(c_dir.var(0).max() / 4000)))
    np.testing.assert_allclose(c_syn.mean(0), c_dir.mean(0), atol=4 * float(jnp.sqrt(c_dir.var(0).max() / 2000)))
    np.testing.assert_allclose(c_syn.var(0), c_dir.var(0), rtol=0.12)
    n_syn, n_dir = (np.asarray(jax.jit(jax.vmap(systems.aoa_noise_estimate))(c)) for c in (c_syn, c_dir))
    for l in range(sc.n_stations):
        assert stats.ks_2samp(n_syn[:, l], n_dir[:, l]).pvalue > 1e-3
    # The noise estimate is close to the truth: within 10% at N = 256 snapshots.
    np.testing.assert_allclose(n_dir.mean(0), sc.noise_var, rtol=0.1)


@pytest.mark.parametrize("system", NEW_SYSTEMS)
def test_rollout_rewards_are_the_systems_bound_and_the_estimate_tracks(system):
    """A short random rollout: every reward is -log10 of the system's bound of the geometry after
    the move; observations are finite and shaped as in dpd; from a good geometry, standing still,
    the central station's estimate is within 5 bounds of the emitter at reset and stays there."""
    env = LocationEnv(EnvConfig(t_max=6, system=system))
    params = env.default_params()
    world = params.world
    n_envs = 8

    @jax.jit
    def run(key):
        k0, key = jax.random.split(key)
        obs0, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n_envs), params)

        def body(state, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (n_envs, 3), 0, env.config.n_actions)
            obs, state, r, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, n_envs), state, a, params)
            return state, (state.stations, r, obs.central)

        _, out = jax.lax.scan(body, state, jax.random.split(key, env.config.t_max))
        # Standing still at a good geometry: reset's estimate, then the tracker's.
        truth = world.scenario(GOOD)
        ks = jax.random.split(jax.random.PRNGKey(7), 4)
        est = [env.locate(*env.sense(ks[0], world, truth), world)]
        for k in ks[1:]:
            data, known = env.sense(k, world, truth)
            est.append(env.track(data, known, est[-1], world))
        return obs0, out, jnp.stack(est), env.bound(truth)

    obs0, (stations, rewards, central), est, b_good = run(jax.random.PRNGKey(0))
    assert obs0.central.shape == (n_envs, EnvConfig().central_obs_size)
    assert np.all(np.isfinite(np.asarray(central)))
    expect = jax.vmap(jax.vmap(lambda st: -jnp.log10(jnp.minimum(systems.error_bound(world.scenario(st), system),
                                                                 1e4))))(stations)
    np.testing.assert_allclose(rewards, expect, rtol=1e-4, atol=1e-6)  # float32: the Schur complement rounds differently in- and outside the rollout
    # The system's own bound, not dpd's: unknown t0 loses information (little on a ring), aoa much more.
    dpd_bound = float(systems.error_bound(world.scenario(GOOD), "dpd"))
    assert float(b_good) > (1.5 if system == "aoa" else 1.001) * dpd_bound
    err = np.linalg.norm(np.asarray(est) - np.asarray(world.emitter), axis=-1)
    print(f"{system}: bound {float(b_good):.2f} m (dpd {dpd_bound:.2f} m), estimate errors {np.round(err, 2)} m")
    assert np.all(err < 5 * float(b_good)), err


@pytest.mark.parametrize("system", NEW_SYSTEMS)
def test_no_system_observes_the_truth(system):
    """As tests/test_env.py's preset test, for each new system: observations, reset estimate and
    tracker computed from the same intercepted data are identical from another world's truth
    (other emitter, noise field and gains) and finite with NaN placeholders in the knowledge."""
    env = LocationEnv(EnvConfig(system=system))
    world = World.default()
    other = World.random(jax.random.PRNGKey(9), random_emitter=True)
    stations = env.sample_starts(jax.random.PRNGKey(3), world)

    def view(truth_world, data, nh, estimate):
        known = known_scenario(truth_world, stations, nh)
        obs = env.observe(data, known, jnp.array(1), estimate, truth_world)
        return obs.agents, obs.central, env.track(data, known, estimate, truth_world), env.locate(data, known, truth_world)

    @jax.jit
    def both():
        data, known = env.sense(jax.random.PRNGKey(4), world, world.scenario(stations))
        est = jnp.array([300.0, -200.0])
        return view(world, data, known.noise_var, est), view(other, data, known.noise_var, est)

    a, b = both()
    for x, y in zip(a, b):
        assert np.all(np.isfinite(np.asarray(x)))
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("system", NEW_SYSTEMS)
def test_training_command_takes_every_system(system, tmp_path):
    """``python -m dpdjax.train --preset P --system S`` trains P's config with S, and the resume
    command it prints carries the flag (training itself: tests/test_experiments.py's
    system_training quick preset trains every system)."""
    from dpdjax.cli import Args, resume_command, train_config
    from dpdjax.cliutil import parse
    from dpdjax.config import PRESETS
    args = parse(Args, ["--preset", "quick", "--system", system, "--out", str(tmp_path)])
    config = train_config(args)
    assert config.env.system == system
    assert dataclasses.replace(config, env=dataclasses.replace(config.env, system="dpd")) == PRESETS["quick"].config
    assert f"--system {system}" in resume_command(args)
    assert train_config(parse(Args, ["--preset", "quick", "--out", str(tmp_path)])).env.system == "dpd"
