"""The passive-location task behind PettingZoo's ``ParallelEnv`` API (``pip install pettingzoo``).

NumPy in and out, one episode at a time; LocationEnv's jitted ``reset`` / ``step`` run
underneath (compiled once per EnvConfig, shared by all instances):

    >>> from dpdjax.integrations.pettingzoo import ParallelEnv
    >>> env = ParallelEnv()                        # the paper scenario, default world
    >>> obs, infos = env.reset(seed=0)             # obs["station_0"]: float32 [D]
    >>> while env.agents:
    ...     actions = {a: env.action_space(a).sample() for a in env.agents}
    ...     obs, rewards, terminations, truncations, infos = env.step(actions)
    >>> infos["station_0"]["bound"]                # the final geometry's error bound, m

Observations follow :func:`dpdjax.integrations.observation_matrix` (the layout of the JaxMARL
adapter). Every agent gets the team reward. An episode ends by truncation at step ``t_max``
(``truncations`` all True, ``terminations`` always False); ``agents`` is then empty until the
next ``reset``. ``infos[agent]``: "bound" (m), "estimate_error" (m), "in_low_snr" (bool) after
a step; "bound" of the start after a reset.
"""

from __future__ import annotations

import functools
from typing import Any, Dict, Optional, Tuple

import gymnasium
import jax
import numpy as np
from pettingzoo.utils.env import ParallelEnv as _PZParallelEnv

from dpdjax.config import PRESETS
from dpdjax.env import EnvConfig, EnvParams, LocationEnv
from dpdjax.integrations import agent_names, obs_size, observation_matrix
from dpdjax.physics import World

__all__ = ["ParallelEnv"]


@functools.lru_cache(maxsize=None)
def _programs(config: EnvConfig):
    """Jitted ``reset(key, params) -> (next key, obs [L, D], state)`` and ``step(key, state,
    actions [L] int32, params) -> (next key, obs [L, D], state, reward [], done [], info)`` for
    ``config``; each splits the key chain itself (one dispatch per call)."""
    env = LocationEnv(config)

    def reset(key, params):
        key, k = jax.random.split(key)
        obs, state = env.reset(k, params)
        return key, observation_matrix(config, obs), state

    def step(key, state, actions, params):
        key, k = jax.random.split(key)
        obs, state, reward, done, info = env.step(k, state, actions, params)
        return key, observation_matrix(config, obs), state, reward, done, info

    return jax.jit(reset), jax.jit(step)


class ParallelEnv(_PZParallelEnv):
    """LocationEnv as a PettingZoo parallel environment.

    Args:
      config: the environment; default the paper preset's (``PRESETS["paper"].config.env``).
      world: the map; default ``World.default()``.
      render_mode: None, or "ansi" (``render()`` returns a line of text: step, bound, stations).

    Seeding: ``reset(seed=s)`` restarts the key chain at ``PRNGKey(s)``; ``reset()`` continues
    it (a first ``reset()`` without a seed draws one from the OS).
    """

    metadata = {"name": "dpdjax_location_v0", "render_modes": ["ansi"], "is_parallelizable": True}

    def __init__(self, config: Optional[EnvConfig] = None, world: Optional[World] = None,
                 render_mode: Optional[str] = None):
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode: must be None or 'ansi', got {render_mode!r}")
        self.config = PRESETS["paper"].config.env if config is None else config
        self.params = EnvParams(world=World.default(self.config.n_emitters) if world is None else world)
        self.render_mode = render_mode
        self.possible_agents = agent_names(self.config)
        self.agents = []
        D = obs_size(self.config)
        self.observation_spaces = {a: gymnasium.spaces.Box(-np.inf, np.inf, (D,), np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: gymnasium.spaces.Discrete(self.config.n_actions) for a in self.possible_agents}
        self._reset, self._step = _programs(self.config)
        self._key = None
        self._state = None

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """Box(-inf, inf, (D,), float32), the same object on every call."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """Discrete(n_actions), the same object on every call."""
        return self.action_spaces[agent]

    def _split(self, obs: np.ndarray) -> Dict[str, np.ndarray]:
        return {a: np.asarray(obs[i], np.float32) for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None
              ) -> Tuple[Dict[str, np.ndarray], Dict[str, Dict[str, Any]]]:
        """Start an episode.  Returns ({agent: obs [D] float32}, {agent: {"bound": m}}); ``options`` is unused."""
        if seed is not None or self._key is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0]) if seed is None else int(seed)
            self._key = jax.random.PRNGKey(seed)
        self._key, obs, self._state = self._reset(self._key, self.params)
        self.agents = list(self.possible_agents)
        obs, bound = jax.device_get((obs, self._state.bound))
        bound = float(bound)
        return self._split(obs), {a: {"bound": bound} for a in self.agents}

    def step(self, actions: Dict[str, Any]):
        """Move every station.  ``actions``: {agent: int in [0, n_actions)} for every live agent.

        Returns ({agent: obs [D]}, {agent: team reward}, {agent: False} terminations,
        {agent: t == t_max} truncations, {agent: {"bound", "estimate_error", "in_low_snr"}}).
        """
        if not self.agents:
            raise RuntimeError("step: the episode is over (or never started); call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"actions: missing agents {missing}")
        a = np.asarray([int(actions[n]) for n in self.possible_agents], np.int32)
        self._key, obs, self._state, reward, done, info = self._step(self._key, self._state, a, self.params)
        obs, reward, done, info = jax.device_get((obs, reward, done, info))
        agents = self.agents
        reward, done = float(reward), bool(done)
        infos = {n: {"bound": float(info["bound"]), "estimate_error": float(info["estimate_error"]),
                     "in_low_snr": bool(info["in_low_snr"][i])}
                 for i, n in enumerate(self.possible_agents) if n in agents}
        out = (self._split(obs), {n: reward for n in agents}, {n: False for n in agents},
               {n: done for n in agents}, infos)
        if done:
            self.agents = []
        return out

    def render(self) -> Optional[str]:
        """None, or (render_mode "ansi") one line: step, current bound, station positions."""
        if self.render_mode is None or self._state is None:
            return None
        s = self._state
        pos = " ".join(f"({x:.0f}, {y:.0f})" for x, y in np.asarray(s.stations))
        return f"t={int(s.t)} bound={float(s.bound):.3g} m stations {pos}"

    def close(self) -> None:
        """Nothing to release."""
