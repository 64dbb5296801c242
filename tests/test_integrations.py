"""The JaxMARL and PettingZoo adapters (dpdjax.integrations): API contracts, auto-reset, and
agreement with LocationEnv and with dpdjax's evaluation episodes.

Each compiled program is built once per module (fixtures); small t_max keeps rollouts short.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jaxmarl = pytest.importorskip("jaxmarl")
pettingzoo = pytest.importorskip("pettingzoo")

from jaxmarl.wrappers.baselines import LogWrapper  # noqa: E402
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from dpdjax.config import PRESETS  # noqa: E402
from dpdjax.env import EnvConfig, LocationEnv  # noqa: E402
from dpdjax.integrations import agent_names, obs_size, observation_matrix  # noqa: E402
from dpdjax.integrations.jaxmarl import JaxMARLEnv, evaluate_policy  # noqa: E402
from dpdjax.integrations.pettingzoo import ParallelEnv  # noqa: E402

N_EPISODES = 64
T_MAX = 4
CFG = EnvConfig(t_max=T_MAX)
F, C, L = CFG.agent_obs_size, CFG.central_obs_size, CFG.n_stations


@pytest.fixture(scope="module")
def env():
    return JaxMARLEnv(CFG)


@pytest.fixture(scope="module")
def rollout(env):
    """64 episodes through LogWrapper(JaxMARLEnv), jit + vmap, for t_max + 1 steps (one
    auto-reset). Returns the reset, then per step (key, actions, outputs)."""
    wrapped = LogWrapper(env)
    reset = jax.jit(jax.vmap(wrapped.reset))
    step = jax.jit(jax.vmap(wrapped.step))
    keys = jax.random.split(jax.random.PRNGKey(0), T_MAX + 2)
    first = reset(jax.random.split(keys[0], N_EPISODES))
    obs, state = first
    steps = []
    for t in range(T_MAX + 1):
        k_act, k_env = jax.random.split(keys[t + 1])
        actions = {a: jax.random.randint(k, (N_EPISODES,), 0, CFG.n_actions)
                   for a, k in zip(env.agents, jax.random.split(k_act, L))}
        step_keys = jax.random.split(k_env, N_EPISODES)
        prev = state
        obs, state, rewards, dones, info = step(step_keys, state, actions)
        steps.append(dict(keys=step_keys, actions=actions, prev=prev, obs=obs, state=state, rewards=rewards,
                          dones=dones, info=info))
    return dict(reset=first, steps=steps, reset_fn=reset)


# ---------------------------------------------------------------------------------------
# JAXMARL
# ---------------------------------------------------------------------------------------
def test_jaxmarl_api(env, rollout):
    assert isinstance(env, jaxmarl.environments.multi_agent_env.MultiAgentEnv)
    assert env.agents == ["station_0", "station_1", "station_2"] == agent_names(CFG)
    assert env.num_agents == L and env.central_agent == f"station_{CFG.central}"
    for a in env.agents:
        assert env.observation_space(a).shape == (obs_size(CFG),) == (F + C + L,)
        assert env.action_space(a).n == CFG.n_actions
    avail = env.get_avail_actions(jax.tree.map(lambda x: x[0], rollout["reset"][1].env_state))
    assert all(bool(avail[a].all()) and avail[a].shape == (CFG.n_actions,) for a in env.agents)
    assert JaxMARLEnv().config == PRESETS["paper"].config.env


def test_jaxmarl_jit_vmap_shapes(env, rollout):
    obs, state = rollout["reset"]
    D = obs_size(CFG)
    assert set(obs) == set(env.agents) and all(obs[a].shape == (N_EPISODES, D) for a in env.agents)
    assert state.env_state.env_state.stations.shape == (N_EPISODES, L, 2)  # LogEnvState -> LocationState -> EnvState
    assert np.all(np.asarray(state.env_state.step) == 0)
    s = rollout["steps"][0]
    assert all(s["obs"][a].shape == (N_EPISODES, D) for a in env.agents)
    assert all(s["rewards"][a].shape == (N_EPISODES,) for a in env.agents)
    assert set(s["dones"]) == set(env.agents) | {"__all__"}
    for k in ("bound", "estimate_error", "in_low_snr", "returned_episode_returns"):
        assert s["info"][k].shape == (N_EPISODES, L), k
    assert np.all(np.isfinite(np.asarray(s["rewards"]["station_0"])))
    # the team reward for every agent
    for a in env.agents:
        np.testing.assert_array_equal(s["rewards"][a], s["rewards"]["station_0"])


def test_jaxmarl_auto_reset_at_t_max(env, rollout):
    steps = rollout["steps"]
    for t, s in enumerate(steps, start=1):
        done = np.asarray(s["dones"]["__all__"])
        assert np.all(done == (t == T_MAX)), t  # done exactly at step t_max, in every episode
        for a in env.agents:
            np.testing.assert_array_equal(s["dones"][a], done)
        expect_t = t % T_MAX  # after step t_max: a fresh episode at t = 0
        assert np.all(np.asarray(s["state"].env_state.env_state.t) == expect_t)
        assert np.all(np.asarray(s["state"].env_state.step) == expect_t)
    # the state after step t_max is reset(split(key)[1]), as MultiAgentEnv.step draws it (two
    # separately compiled programs: equal up to float32 rounding)
    s = steps[T_MAX - 1]
    fresh_obs, fresh = rollout["reset_fn"](jax.vmap(lambda k: jax.random.split(k)[1])(s["keys"]))
    for x, y in zip(jax.tree.leaves(fresh.env_state), jax.tree.leaves(s["state"].env_state)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-3)
    for a in env.agents:
        np.testing.assert_allclose(fresh_obs[a], s["obs"][a], rtol=1e-5, atol=1e-5)


def test_jaxmarl_log_wrapper_episode_return(env, rollout):
    steps = rollout["steps"]
    total = sum(np.asarray(s["rewards"]["station_0"], np.float64) for s in steps[:T_MAX])  # [N]
    info = steps[T_MAX - 1]["info"]
    assert np.all(np.asarray(info["returned_episode"]))
    np.testing.assert_allclose(info["returned_episode_returns"], np.repeat(total[:, None], L, 1), rtol=1e-5)
    np.testing.assert_array_equal(info["returned_episode_lengths"], T_MAX)
    assert not np.any(np.asarray(steps[0]["info"]["returned_episode"]))


def test_jaxmarl_step_env_matches_location_env(env, rollout):
    s = rollout["steps"][1]  # a mid-episode state
    state = s["prev"].env_state  # LogWrapper state -> the adapter's state
    step_env = jax.jit(jax.vmap(env.step_env))
    obs, new, rewards, dones, info = step_env(s["keys"], state, s["actions"])
    a = jnp.stack([s["actions"][n] for n in env.agents], -1)  # [N, L]
    base = LocationEnv(CFG)
    ref_obs, ref_state, ref_r, ref_done, ref_info = jax.jit(jax.vmap(base.step, in_axes=(0, 0, 0, None)))(
        s["keys"], state.env_state, a, env.params)
    # two compiled programs: equal up to float32 rounding (XLA may fuse them differently)
    close = lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)
    for n in env.agents:
        close(rewards[n], ref_r)
        np.testing.assert_array_equal(dones[n], ref_done)
    for x, y in zip(jax.tree.leaves(ref_state), jax.tree.leaves(new.env_state)):  # m; the Newton-refined
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-3)                     # estimate amplifies rounding
    close(info["bound"][:, 0], ref_info["bound"])
    # observation layout, against LocationEnv's own observation
    for i, n in enumerate(env.agents):
        o = np.asarray(obs[n])
        close(o[:, :F], ref_obs.agents[:, i])
        central = o[:, F:F + C]
        if i == CFG.central:
            close(central, ref_obs.central)
            assert np.abs(central).sum() > 0
        else:
            assert np.all(central == 0.0)
        np.testing.assert_array_equal(o[:, F + C:], np.broadcast_to(np.eye(L)[i], (N_EPISODES, L)))


def test_observation_matrix_layout():
    from dpdjax.env import Observation
    rng = np.random.default_rng(0)
    obs = Observation(agents=jnp.asarray(rng.normal(size=(2, L, F)), jnp.float32),
                      central=jnp.asarray(rng.normal(size=(2, C)), jnp.float32))
    cfg = EnvConfig(central=2)
    m = np.asarray(observation_matrix(cfg, obs))
    assert m.shape == (2, L, F + C + L)
    np.testing.assert_array_equal(m[:, 2, F:F + C], obs.central)
    assert np.all(m[:, :2, F:F + C] == 0)


@pytest.mark.slow
def test_evaluate_policy_reproduces_dpdjax_evaluation():
    """evaluate_policy runs on dpdjax.evaluation.evaluate's starts and noise: replaying the
    evaluation's random-policy actions through the adapter gives its observations and bounds."""
    from dpdjax.evaluation import evaluate
    from dpdjax.train import init_params, make_components

    config = PRESETS["test"].config  # t_max 8, 32 evaluation episodes
    params = init_params(make_components(config), jax.random.PRNGKey(1))
    _, rand = jax.device_get(evaluate(config, params))
    env = JaxMARLEnv(config.env)
    rand_obs, rand_actions = jax.tree.map(jnp.asarray, (rand.obs, rand.actions))

    def replay(carry, obs):  # carry: (step, largest observation mismatch so far)
        t, err = carry
        want = observation_matrix(config.env, jax.tree.map(lambda x: x[t], rand_obs))  # [N, L, D]
        got = jnp.stack([obs[a] for a in env.agents], 1)
        acts = {a: rand_actions[t][:, i] for i, a in enumerate(env.agents)}
        return (t + 1, jnp.maximum(err, jnp.abs(got - want).max())), acts

    out = evaluate_policy(env, replay, (jnp.int32(0), jnp.float32(0.0)), config)
    # same noise (observations) and starts, up to float32 rounding between two compiled programs
    assert int(out["carry"][0]) == config.env.t_max and float(out["carry"][1]) < 1e-4
    np.testing.assert_allclose(out["initial_bound"], rand.prev_bounds[0], rtol=1e-5)
    np.testing.assert_allclose(out["bound"], rand.bounds, rtol=1e-4)
    np.testing.assert_allclose(out["stations"], rand.stations, rtol=1e-5, atol=1e-2)


# ---------------------------------------------------------------------------------------
# PETTINGZOO
# ---------------------------------------------------------------------------------------
PZ_CFG = EnvConfig(t_max=8)


def test_pettingzoo_parallel_api_test():
    env = ParallelEnv(PZ_CFG)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=20)  # two resets, each a whole episode
    assert not [w for w in caught if "pettingzoo" in w.filename], [str(w.message) for w in caught]


def test_pettingzoo_seed_test():
    parallel_seed_test(lambda: ParallelEnv(PZ_CFG), num_cycles=20)


def test_pettingzoo_episode_truncates_at_t_max():
    env = ParallelEnv(PZ_CFG, render_mode="ansi")
    obs, infos = env.reset(seed=7)
    assert env.agents == env.possible_agents == agent_names(PZ_CFG)
    D = obs_size(PZ_CFG)
    for a in env.agents:
        assert isinstance(obs[a], np.ndarray) and obs[a].dtype == np.float32 and obs[a].shape == (D,)
        assert env.observation_space(a).contains(obs[a])
        assert (np.abs(obs[a][F:F + C]).sum() > 0) == (a == f"station_{PZ_CFG.central}")
    assert infos["station_0"]["bound"] > 0
    for t in range(1, PZ_CFG.t_max + 1):
        obs, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
        assert not any(terms.values())
        assert all(v == (t == PZ_CFG.t_max) for v in truncs.values()), t
        assert len(set(rewards.values())) == 1 and isinstance(rewards["station_0"], float)
        assert set(infos["station_1"]) == {"bound", "estimate_error", "in_low_snr"}
    assert env.agents == []
    assert env.render().startswith(f"t={PZ_CFG.t_max} ")
    with pytest.raises(RuntimeError):
        env.step({a: 0 for a in env.possible_agents})
    env.close()
