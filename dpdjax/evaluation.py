"""Evaluation of trained policies: the fixed evaluation episodes, the held-out maps, and the
summary metrics every run reports.

* :func:`evaluate` rolls a policy out greedily and a uniform random policy on the same starts
  and noise (one compiled program).
* :func:`heldout_worlds` is the one source of held-out maps (training never draws from its key
  chain): the trainer's evaluation of ``random_worlds`` presets and the experiments use it.
* :func:`summarize` turns the two trajectories into the ``summary.json`` fields.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from dpdjax.config import TrainConfig
from dpdjax.env import EnvParams
from dpdjax.physics import World
from dpdjax.plotting import save_map
from dpdjax.runio import atomic_write_json, read_run
from dpdjax.train import GREEDY, RANDOM, Trajectory, broadcast_world, make_components, rollout

HELDOUT_MAP_SEED = 777  # key chain of the held-out maps: fold_in(PRNGKey(777), i) for map i
CLUMP_M = 500.0  # m: two stations closer than this share one position (the gaps on the 1 km ring are ~1.7 km apart)


def heldout_worlds(n: int, *, n_regions: int = 8, random_emitter: bool = False,
                   seed: int = HELDOUT_MAP_SEED) -> World:
    """``n`` held-out random maps (``World.random``), map i from key fold_in(PRNGKey(seed), i).
    A leading [n] axis on every leaf. Training maps come from the runner's key chain
    (``PRNGKey(training seed)``), never from this one."""
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(n))
    return jax.vmap(lambda k: World.random(k, n_regions=n_regions, random_emitter=random_emitter))(keys)


def repeat_worlds(worlds: World, k: int) -> World:
    """Each world repeated k times (map-major): [n] -> [n k]."""
    return jax.tree.map(lambda x: jnp.repeat(x, k, axis=0), worlds)


def eval_env_params(config: TrainConfig) -> EnvParams:
    """The evaluation worlds of a config, one per episode: the default world, or
    (``random_worlds``) ``eval_episodes`` held-out maps (:func:`heldout_worlds`)."""
    if config.random_worlds:
        return EnvParams(world=heldout_worlds(config.eval_episodes, n_regions=config.n_regions,
                                              random_emitter=config.random_emitter))
    return broadcast_world(World.default(), config.eval_episodes)


def evaluate(config: TrainConfig, params, env_params: EnvParams | None = None,
             key: jax.Array | None = None, mesh: Mesh | None = None) -> Tuple[Trajectory, Trajectory]:
    """Roll out the trained policy (greedy) and the uniform random policy on the fixed
    evaluation starts (key ``eval_seed``; the same starts and noise for both).

    One compiled rollout, mapped over the two modes. The starts' bounds are
    ``traj.prev_bounds[0]``. Returns (greedy trajectory, random trajectory), each [T, N, ...]
    with N = ``config.eval_episodes``.

    Args:
      env_params: the worlds to evaluate on, one per episode (a leading axis of size
        ``config.eval_episodes`` on every leaf); default :func:`eval_env_params`.
      key: the starts' and noise key; default ``PRNGKey(config.eval_seed)``.
      mesh: split the episodes over these devices.
    """
    return _evaluate(config, mesh, params, env_params, key)  # one positional signature: one compile


@functools.partial(jax.jit, static_argnums=(0, 1))
def _evaluate(config: TrainConfig, mesh: Mesh | None, params, env_params, key):
    parts = make_components(config, mesh)
    env_params = eval_env_params(config) if env_params is None else env_params
    key = jax.random.PRNGKey(config.eval_seed) if key is None else key
    run = lambda mode: rollout(parts, params, key, n_envs=config.eval_episodes, mode=mode, env_params=env_params)
    both = jax.lax.map(run, jnp.array([GREEDY, RANDOM]))
    return jax.tree.map(lambda x: x[0], both), jax.tree.map(lambda x: x[1], both)


def min_separation(stations: np.ndarray) -> np.ndarray:
    """Smallest distance between two stations of each geometry.  [..., L, 2] m -> [...] m."""
    stations = np.asarray(stations)
    d = np.linalg.norm(stations[..., :, None, :] - stations[..., None, :, :], axis=-1)
    L = stations.shape[-2]
    return np.min(np.where(np.eye(L, dtype=bool), np.inf, d), axis=(-1, -2))


def summarize(greedy: Trajectory, random: Trajectory) -> dict:
    """The evaluation fields of ``summary.json`` from :func:`evaluate`'s two trajectories
    (host arrays or device arrays; greedy = the trained policy).

    Fields (m unless stated): final_bound_m (mean over episodes of the last step's bound),
    final_bound_std_m, final_bound_median_m, random_bound_m (the random policy's),
    initial_bound_m (the starts'), final_stations_in_low_snr (fraction of final stations in
    low-SNR regions), final_min_separation_m (mean closest pair), final_clumped_fraction
    (episodes ending with two stations within :data:`CLUMP_M`), eval_episodes.
    """
    final_b = np.asarray(greedy.bounds[-1])
    sep = min_separation(np.asarray(greedy.stations[-1]))
    return dict(
        final_bound_m=float(final_b.mean()),
        final_bound_std_m=float(final_b.std()),
        final_bound_median_m=float(np.median(final_b)),
        random_bound_m=float(np.asarray(random.bounds[-1]).mean()),
        initial_bound_m=float(np.asarray(greedy.prev_bounds[0]).mean()),
        final_stations_in_low_snr=float(np.asarray(greedy.in_low_snr[-1]).mean()),
        final_min_separation_m=float(sep.mean()),
        final_clumped_fraction=float((sep < CLUMP_M).mean()),
        eval_episodes=int(final_b.shape[0]),
    )


def evaluate_run_dir(run_dir: str, out: str, *, step: Optional[int] = None, episodes: Optional[int] = None) -> dict:
    """Evaluate a training run directory (``dpdjax evaluate``): the greedy and random policies
    on the run's evaluation episodes (or the first ``episodes`` of that many starts).

    Writes ``out/evaluation.json`` (the :func:`summarize` fields plus ``n_episodes``, ``run``,
    ``step``, ``seed``, ``preset``) and ``out/evaluation.png`` (the first episode's world, the
    greedy trajectories of up to 8 episodes). Returns the JSON dict.
    """
    run = read_run(run_dir, step)
    config = run.config if episodes is None else dataclasses.replace(run.config, eval_episodes=episodes)
    greedy, rand = jax.device_get(evaluate(config, run.runner.params))
    result = dict(summarize(greedy, rand), n_episodes=config.eval_episodes, run=str(run_dir), step=run.step,
                  seed=run.seed, preset=run.preset)
    os.makedirs(out, exist_ok=True)
    world = jax.tree.map(lambda x: x[0], eval_env_params(config).world)
    stations = np.asarray(greedy.stations)  # [T, N, L, 2]
    save_map(os.path.join(out, "evaluation.png"), world,
             trajectories={f"episode {i}": stations[:, i] for i in range(min(8, stations.shape[1]))},
             title=f"{run.preset}, seed {run.seed}, update {run.step}: greedy trajectories")
    atomic_write_json(os.path.join(out, "evaluation.json"), result)
    return result
