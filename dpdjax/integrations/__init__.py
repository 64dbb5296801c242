"""Adapters of :class:`dpdjax.env.LocationEnv` to other multi-agent RL interfaces.

* :mod:`dpdjax.integrations.jaxmarl`: ``JaxMARLEnv``, a JaxMARL ``MultiAgentEnv`` (pure JAX:
  jit, vmap, auto-reset), for JaxMARL's baselines (IPPO, MAPPO, ...) and wrappers.
* :mod:`dpdjax.integrations.pettingzoo`: ``ParallelEnv``, PettingZoo's parallel API (NumPy in
  and out, one episode at a time, jitted underneath).

The submodules import their (optional) libraries; this package itself needs only dpdjax, and
holds the one observation layout both adapters share:

    agent i's observation [D], D = F + C + L  (F = agent_obs_size, C = central_obs_size)
      [0, F)        its own features (``Observation.agents[i]``)
      [F, F + C)    the central view (``Observation.central``) for the central station
                    ``station_{config.central}``; zeros for the vice stations
      [F + C, D)    its one-hot station id

Agents are named ``station_0`` ... ``station_{L-1}``; every agent gets the team reward; every
action is always available; episodes last exactly ``t_max`` steps. The adapters do not change
``LocationEnv``: their rewards, states and dynamics are its own.
"""

from __future__ import annotations

from typing import List

import jax
import jax.numpy as jnp

from dpdjax.env import EnvConfig, Observation

__all__ = ["agent_names", "obs_size", "observation_matrix"]


def agent_names(config: EnvConfig) -> List[str]:
    """``["station_0", ..., "station_{L-1}"]``; the central one is ``station_{config.central}``."""
    return [f"station_{i}" for i in range(config.n_stations)]


def obs_size(config: EnvConfig) -> int:
    """D = agent_obs_size + central_obs_size + n_stations: every agent's observation size."""
    return config.agent_obs_size + config.central_obs_size + config.n_stations


def observation_matrix(config: EnvConfig, obs: Observation) -> jax.Array:
    """Every agent's observation in the shared layout (module docstring).

    Args:
      obs: LocationEnv's observation, agents [..., L, F] and central [..., C] (any leading batch).

    Returns:
      [..., L, D], row i agent ``station_i``'s observation (dtype of ``obs.agents``).
    """
    L = config.n_stations
    batch = obs.agents.shape[:-2]
    is_central = (jnp.arange(L) == config.central)[:, None]  # [L, 1]
    central = jnp.where(is_central, obs.central[..., None, :], 0.0).astype(obs.agents.dtype)  # [..., L, C]
    ids = jnp.broadcast_to(jnp.eye(L, dtype=obs.agents.dtype), batch + (L, L))  # [..., L, L]
    return jnp.concatenate([obs.agents, central, ids], axis=-1)
