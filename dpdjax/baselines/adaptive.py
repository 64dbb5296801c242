"""Sense and search: a non-learned policy with exactly the agents' information.

The geometry baselines of :mod:`dpdjax.baselines.gradient` and :mod:`~dpdjax.baselines.evolution`
place stations with a model of the map (the true one, or the empirical one without its low-SNR
regions) and the true emitter. The agents have neither: they see only what their stations
intercept. This baseline plays the agents' game with the agents' information, as a rule
(:mod:`dpdjax.rule`: each station heads for its slot on the ring of best free-space positions
around the central station's DPD estimate, and a station whose measured noise rise is high
searches along and around the ring on measured SNR only).

It gets the agents' observations (its own SNR and position; the central station's estimate,
which the agents with messages or ``share_estimate`` see too), the same action set (each step
the action whose displacement lands nearest the wanted spot) and the same step budget
(``t_max``); the environment's moves, starts and noise are the agents' (:func:`policy_rollout`
uses :func:`dpdjax.train.rollout`'s key chain, so one key gives both the same starts and noise).
Nothing of it reads the true emitter, the gains or the noise field.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Tuple

import jax
import jax.numpy as jnp

from dpdjax.env import EnvParams, LocationEnv, Observation, action_displacements
from dpdjax.rule import (N_RINGS, OFFSET_ORDER, SearchConfig, SearchState, candidate_spot, decide,  # noqa: F401
                         init_search, ring_slots)

Array = jax.Array


def search_step(state: SearchState, obs: Observation, *, env: LocationEnv, half_extent: float,
                forbidden_radius: float, config: SearchConfig = SearchConfig()) -> Tuple[SearchState, Array]:
    """One decision of the rule for one episode: the new memory and the actions [L] int32
    (:func:`dpdjax.rule.decide`).

    Reads the observation only: own positions (``agents[:, 0:2]``), own SNR estimates
    (``agents[:, 3]``, dB / 20) and the central station's estimate (``central[-2:]``).
    """
    return decide(state, obs.agents[:, 0:2] * half_extent, obs.agents[:, 3] * 20.0, obs.central[-2:] * half_extent,
                  action_displacements(env.config), forbidden_radius=forbidden_radius, config=config)


class PolicyTrajectory(NamedTuple):
    """A rollout of a rule policy, time-major [T, N, ...] like the agents' trajectories.

    bounds, prev_bounds: [T, N] m after / before each step; in_low_snr: [T, N, L] bool;
    stations: [T, N, L, 2] m after each step; estimate_error: [T, N] m (the central estimate's).
    """

    bounds: Array
    prev_bounds: Array
    in_low_snr: Array
    stations: Array
    estimate_error: Array


def policy_rollout(env: LocationEnv, env_params: EnvParams, key: Array, *, n_envs: int,
                   init: Callable[[], object], step: Callable) -> PolicyTrajectory:
    """``n_envs`` episodes of ``t_max`` steps of a rule ``step(memory, obs) -> (memory, actions [L])``
    (per episode; ``init()`` its first memory), on per-episode worlds ``env_params`` ([n_envs]
    leading axis). The key chain is :func:`dpdjax.train.rollout`'s, so the same key gives the
    same starts and the same noise as the agents' evaluation."""
    _, k_reset, k_steps = jax.random.split(key, 3)
    obs, state = jax.vmap(env.reset)(jax.random.split(k_reset, n_envs), env_params)
    memory = jax.vmap(lambda _: init())(jnp.arange(n_envs))

    def body(c, k):
        memory, obs, state = c
        _, _, k_env = jax.random.split(k, 3)
        memory, actions = jax.vmap(step)(memory, obs)
        obs2, state2, _, _, info = jax.vmap(env.step)(jax.random.split(k_env, n_envs), state, actions, env_params)
        out = PolicyTrajectory(bounds=info["bound"], prev_bounds=state.bound, in_low_snr=info["in_low_snr"],
                               stations=state2.stations, estimate_error=info["estimate_error"])
        return (memory, obs2, state2), out

    _, traj = jax.lax.scan(body, (memory, obs, state), jax.random.split(k_steps, env.config.t_max))
    return traj


def sense_and_search(env: LocationEnv, env_params: EnvParams, key: Array, *, n_envs: int,
                     config: SearchConfig = SearchConfig()) -> PolicyTrajectory:
    """The sense-and-search rule (module docstring) on ``n_envs`` episodes, one world each
    (``env_params``, [n_envs] leading axis; extent and forbidden radius are static fields of
    the world, the same for every episode). Jittable with ``env`` and ``n_envs`` static."""
    world = env_params.world
    step = lambda m, o: search_step(m, o, env=env, half_extent=world.half_extent,
                                    forbidden_radius=world.forbidden_radius, config=config)
    return policy_rollout(env, env_params, key, n_envs=n_envs, init=lambda: init_search(env.config.n_stations),
                          step=step)
