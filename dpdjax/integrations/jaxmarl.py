"""The passive-location task as a JaxMARL ``MultiAgentEnv`` (``pip install jaxmarl``).

``JaxMARLEnv()`` is the paper scenario (``PRESETS["paper"].config.env``) on the default world;
it is pure JAX, so JaxMARL's wrappers (``LogWrapper``) and baselines (IPPO, MAPPO) take it
like one of JaxMARL's own environments:

    >>> from dpdjax.integrations.jaxmarl import JaxMARLEnv
    >>> from jaxmarl.wrappers.baselines import LogWrapper
    >>> env = LogWrapper(JaxMARLEnv())
    >>> obs, state = env.reset(jax.random.PRNGKey(0))          # obs["station_0"]: [D]
    >>> keys = jax.random.split(jax.random.PRNGKey(2), env.num_agents)
    >>> acts = {a: env.action_space(a).sample(k) for a, k in zip(env.agents, keys)}
    >>> obs, state, rewards, dones, info = env.step(jax.random.PRNGKey(1), state, acts)

Observations follow :func:`dpdjax.integrations.observation_matrix` (own features, the central
view for ``station_{config.central}`` only, one-hot id). Rewards: LocationEnv's team reward
for every agent. ``dones[agent]`` and ``dones["__all__"]`` are True exactly at step ``t_max``,
where ``MultiAgentEnv.step`` resets the episode. Info values have one entry per agent (shape
[L], the same for all but ``in_low_snr``), as JaxMARL's baselines expect.

:func:`evaluate_policy` rolls a policy out on dpdjax's own evaluation episodes (the starts and
noise of :func:`dpdjax.evaluation.evaluate`), so a JaxMARL-trained policy's final bound
compares with a dpdjax run's ``final_bound_m``.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct
from jaxmarl.environments.multi_agent_env import MultiAgentEnv, State
from jaxmarl.environments.spaces import Box, Discrete

from dpdjax.config import PRESETS, TrainConfig
from dpdjax.env import EnvConfig, EnvParams, EnvState, LocationEnv, Observation
from dpdjax.integrations import agent_names, obs_size, observation_matrix
from dpdjax.physics import World

Array = jax.Array

__all__ = ["JaxMARLEnv", "LocationState", "evaluation_keys", "evaluate_policy"]


@struct.dataclass
class LocationState(State):
    """JaxMARL state: LocationEnv's state and its last observation.

    Attributes:
      done: [] bool, the episode just ended (JaxMARL's ``State``).
      step: [] int32, steps taken in the episode (= ``env_state.t``).
      env_state: LocationEnv's :class:`~dpdjax.env.EnvState` (stations [L, 2], estimate [2],
        t [], bound []).
      obs: LocationEnv's last :class:`~dpdjax.env.Observation` (agents [L, F], central [C]);
        kept because the observations come from sampled signals, not from ``env_state``.
    """

    env_state: EnvState
    obs: Observation


class JaxMARLEnv(MultiAgentEnv):
    """LocationEnv behind JaxMARL's ``MultiAgentEnv`` API.

    Args:
      config: the environment; default the paper preset's (``PRESETS["paper"].config.env``).
      world: the map; default ``World.default()`` (the paper's, dpdjax's evaluation world).

    Attributes:
      agents: ``["station_0", ..., "station_{L-1}"]``; ``central_agent`` the central one.
      env, params: the wrapped LocationEnv and its EnvParams.
    """

    def __init__(self, config: Optional[EnvConfig] = None, world: Optional[World] = None):
        config = PRESETS["paper"].config.env if config is None else config
        super().__init__(num_agents=config.n_stations)
        self.config = config
        self.env = LocationEnv(config)
        self.params = EnvParams(world=World.default(config.n_emitters) if world is None else world)
        self.agents = agent_names(config)
        self.central_agent = self.agents[config.central]
        D = obs_size(config)
        self.observation_spaces = {a: Box(-jnp.inf, jnp.inf, (D,), jnp.float32) for a in self.agents}
        self.action_spaces = {a: Discrete(config.n_actions) for a in self.agents}

    @property
    def name(self) -> str:
        return "dpdjax_location"

    @property
    def agent_classes(self) -> dict:
        return {"central": [self.central_agent], "vice": [a for a in self.agents if a != self.central_agent]}

    def get_obs(self, state: LocationState) -> Dict[str, Array]:
        """Each agent's observation [D] from the state's stored Observation."""
        m = observation_matrix(self.config, state.obs)  # [..., L, D]
        return {a: m[..., i, :] for i, a in enumerate(self.agents)}

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key: Array) -> Tuple[Dict[str, Array], LocationState]:
        """A fresh episode (``LocationEnv.reset(key, params)``): observations {agent: [D]}, state at t=0."""
        obs, env_state = self.env.reset(key, self.params)
        state = LocationState(done=jnp.zeros((), bool), step=env_state.t, env_state=env_state, obs=obs)
        return self.get_obs(state), state

    @partial(jax.jit, static_argnums=(0,))
    def step_env(self, key: Array, state: LocationState, actions: Dict[str, Array]):
        """One step without auto-reset: ``LocationEnv.step(key, state.env_state, a, params)``
        with a [L] int32 = the agents' actions in order.

        Returns:
          obs {agent: [D]}, state, rewards {agent: []} (the team reward), dones {agent: [],
          "__all__": []} (True at step t_max), info {"bound", "estimate_error", "in_low_snr"}: [L] each.
        """
        a = jnp.stack([jnp.asarray(actions[n]) for n in self.agents]).astype(jnp.int32)
        obs, env_state, reward, done, info = self.env.step(key, state.env_state, a, self.params)
        state = LocationState(done=done, step=env_state.t, env_state=env_state, obs=obs)
        L = self.num_agents
        rewards = {n: reward for n in self.agents}
        dones = {**{n: done for n in self.agents}, "__all__": done}
        info = {"bound": jnp.full((L,), info["bound"]),
                "estimate_error": jnp.full((L,), info["estimate_error"]),
                "in_low_snr": info["in_low_snr"]}
        return self.get_obs(state), state, rewards, dones, info

    @partial(jax.jit, static_argnums=(0,))
    def get_avail_actions(self, state: LocationState) -> Dict[str, Array]:
        """Every action is always available: {agent: [n_actions] bool, all True}."""
        return {a: jnp.ones((self.config.n_actions,), bool) for a in self.agents}


# ---------------------------------------------------------------------------------------
# EVALUATION ON DPDJAX'S EPISODES
# ---------------------------------------------------------------------------------------
def evaluation_keys(config: TrainConfig) -> Tuple[Array, Array]:
    """The keys of :func:`dpdjax.evaluation.evaluate`'s episodes, as ``dpdjax.train.rollout``
    draws them from ``PRNGKey(config.eval_seed)``.

    Returns:
      reset_keys [N, 2] (``JaxMARLEnv.reset``, one per episode) and step_keys [T, N, 2]
      (``JaxMARLEnv.step_env`` at step t), N = eval_episodes, T = env.t_max.
    """
    N, T = config.eval_episodes, config.env.t_max
    _, k_reset, k_steps = jax.random.split(jax.random.PRNGKey(config.eval_seed), 3)
    step_keys = jax.vmap(lambda k: jax.random.split(jax.random.split(k, 3)[2], N))(jax.random.split(k_steps, T))
    return jax.random.split(k_reset, N), step_keys


def evaluate_policy(env: JaxMARLEnv, policy: Callable[[Any, Dict[str, Array]], Tuple[Any, Dict[str, Array]]],
                    carry: Any, config: Optional[TrainConfig] = None) -> Dict[str, Array]:
    """Roll ``policy`` out on dpdjax's evaluation episodes (same starts and noise as
    :func:`dpdjax.evaluation.evaluate`, hence comparable final bounds).

    Args:
      env: the adapter; its config must be ``config.env``, and its world the evaluation world
        (``World.default()``: presets with ``random_worlds`` evaluate on other maps).
      policy: ``policy(carry, obs) -> (carry, actions)``, jax-traceable; obs {agent: [N, D]},
        actions {agent: [N] int} (e.g. greedy: the argmax of the logits).
      carry: the policy's initial state (e.g. GRU states), any pytree.
      config: gives ``eval_seed`` and ``eval_episodes``; default the paper preset's.

    Returns:
      {"bound": [T, N] m after each step, "estimate_error": [T, N] m, "in_low_snr": [T, N, L],
       "reward": [T, N], "stations": [T, N, L, 2] m, "initial_bound": [N] m, "carry": the
       policy's final carry}.
      ``out["bound"][-1].mean()`` is the greedy final bound (dpdjax's ``final_bound_m``).
    """
    config = PRESETS["paper"].config if config is None else config
    if config.env != env.config:
        raise ValueError(f"config.env: must be the adapter's EnvConfig {env.config}, got {config.env}")
    if config.random_worlds:
        raise ValueError("config.random_worlds: the adapter has one world; evaluate random-world presets in dpdjax")
    reset_keys, step_keys = evaluation_keys(config)
    obs, state = jax.vmap(env.reset)(reset_keys)
    first = env.agents[0]

    def body(c, keys):
        carry, obs, state = c
        carry, actions = policy(carry, obs)
        obs, state, rewards, _, info = jax.vmap(env.step_env)(keys, state, actions)
        out = dict(bound=info["bound"][:, 0], estimate_error=info["estimate_error"][:, 0],
                   in_low_snr=info["in_low_snr"], reward=rewards[first], stations=state.env_state.stations)
        return (carry, obs, state), out

    (carry, _, _), traj = jax.lax.scan(body, (carry, obs, state), step_keys)
    return dict(traj, initial_bound=state.env_state.bound, carry=carry)
