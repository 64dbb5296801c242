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

from dpdjax.baselines.adaptive import sense_and_search
from dpdjax.baselines.suite import SuiteBudget, run_suite
from dpdjax.config import TrainConfig
from dpdjax.env import EnvParams
from dpdjax.errors import UsageError
from dpdjax.maps import read_map
from dpdjax.physics import World
from dpdjax.plotting import save_map
from dpdjax.runio import atomic_write_json, read_run
from dpdjax.stats import standard_error
from dpdjax.timing import timed
from dpdjax.train import GREEDY, RANDOM, Trajectory, broadcast_world, make_components, rollout

HELDOUT_MAP_SEED = 777  # key chain of the held-out maps: fold_in(PRNGKey(777), i) for map i
ORACLE = "gradient (true world, oracle)"
CLUMP_M = 500.0  # m: two stations closer than this share one position (the gaps on the 1 km ring are ~1.7 km apart)


def heldout_worlds(n: int, *, n_regions: int = 8, random_emitter: bool = False, ring_regions: int = 0,
                   seed: int = HELDOUT_MAP_SEED) -> World:
    """``n`` held-out random maps (``World.random``), map i from key fold_in(PRNGKey(seed), i).
    A leading [n] axis on every leaf. Training maps come from the runner's key chain
    (``PRNGKey(training seed)``), never from this one."""
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(n))
    return jax.vmap(lambda k: World.random(k, n_regions=n_regions, random_emitter=random_emitter,
                                           ring_regions=ring_regions))(keys)


def repeat_worlds(worlds: World, k: int) -> World:
    """Each world repeated k times (map-major): [n] -> [n k]."""
    return jax.tree.map(lambda x: jnp.repeat(x, k, axis=0), worlds)


def eval_env_params(config: TrainConfig) -> EnvParams:
    """The evaluation worlds of a config, one per episode: the default world, or
    (``random_worlds``) ``eval_episodes`` held-out maps (:func:`heldout_worlds`)."""
    if config.random_worlds:
        return EnvParams(world=heldout_worlds(config.eval_episodes, **config.map_kwargs))
    return broadcast_world(World.default(config.env.n_emitters), config.eval_episodes)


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
    run = lambda mode: rollout(parts, params, key, n_envs=config.eval_episodes, mode=mode, env_params=env_params,
                               store_truth=False)
    both = jax.lax.map(run, jnp.array([GREEDY, RANDOM]))
    return jax.tree.map(lambda x: x[0], both), jax.tree.map(lambda x: x[1], both)


def min_separation(stations: np.ndarray) -> np.ndarray:
    """Smallest distance between two stations of each geometry.  [..., L, 2] m -> [...] m."""
    stations = np.asarray(stations)
    d = np.linalg.norm(stations[..., :, None, :] - stations[..., None, :, :], axis=-1)
    L = stations.shape[-2]
    return np.min(np.where(np.eye(L, dtype=bool), np.inf, d), axis=(-1, -2))


def clumped(stations: np.ndarray) -> np.ndarray:
    """Whether two stations of each geometry are closer than :data:`CLUMP_M` (on the paper's
    map: two stations sharing one gap of the ring).  [..., L, 2] m -> [...] bool."""
    return min_separation(stations) < CLUMP_M


def largest_bearing_gap(stations: np.ndarray, emitter: np.ndarray) -> np.ndarray:
    """The largest angle between the bearings of two neighbouring stations seen from the
    emitter: 360 / L degrees for stations evenly spread around it, 360 for stations on one
    bearing. [..., L, 2] m, [..., 2] m -> [...] degrees."""
    rel = np.asarray(stations, np.float64) - np.asarray(emitter, np.float64)[..., None, :]
    bearing = np.sort(np.arctan2(rel[..., 1], rel[..., 0]), axis=-1)
    wrapped = np.concatenate([bearing, bearing[..., :1] + 2 * np.pi], axis=-1)
    return np.degrees(np.max(np.diff(wrapped, axis=-1), axis=-1))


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


# The baselines ``evaluate_run_dir`` runs beside the policy: a smaller budget than the
# experiments' SuiteBudget() (64 held-out maps took 66 s on 2 cores, compile included).
EVALUATE_BUDGET = SuiteBudget(n_starts=16, steps=200, population=64, generations=100, n_random=64)
SENSE_AND_SEARCH = "sense and search (same starts)"


def run_sense_and_search(config: TrainConfig, worlds: World, key: jax.Array, *, fast_compile: bool = False):
    """Sense and search (:mod:`dpdjax.baselines.adaptive`) in ``config``'s environment on
    per-episode ``worlds`` ([N] batched), from the starts and noise of ``key`` (the agents'
    evaluation key gives the agents' starts). Compiled once per shape. A host
    :class:`~dpdjax.baselines.adaptive.PolicyTrajectory` [T, N, ...]."""
    n = jax.tree.leaves(worlds)[0].shape[0]
    env = make_components(config).env
    traj, _, _ = timed(("sense and search", config.env, n),
                       lambda w, k: sense_and_search(env, EnvParams(world=w), k, n_envs=n), (worlds, key),
                       fast=fast_compile)
    return jax.device_get(traj)


def baseline_bounds(config: TrainConfig, worlds: World, key: jax.Array, *, shared_map: bool,
                    budget: SuiteBudget = EVALUATE_BUDGET, fast_compile: bool = False):
    """Every baseline on per-episode ``worlds`` ([N] batched): the suite (oracle, gradient / GA /
    PSO on the empirical model, circle rule, random placement) once per map (``shared_map``:
    every episode has the first episode's map, so once) and sense and search
    (:mod:`dpdjax.baselines.adaptive`) from the episodes' starts (``key``: the agents' starts
    and noise). Returns (name -> [N] final bounds in m, the map-level ones repeated per episode;
    the oracle's geometries [N, L, 2]; sense and search's trajectories [T, N, L, 2]). With several
    emitters the suite minimises the environment's ``emitter_reward`` objective and there is no
    sense and search (a one-emitter rule; its trajectories are then None)."""
    n = jax.tree.leaves(worlds)[0].shape[0]
    multi = config.env.n_emitters > 1
    ss = None if multi else run_sense_and_search(config, worlds, key, fast_compile=fast_compile)
    maps = jax.tree.map(lambda x: x[:1], worlds) if shared_map else worlds
    suite = run_suite(maps, config.env.n_stations, budget, fast_compile=fast_compile,
                      objective=config.env.emitter_reward)
    per_map = {name: np.asarray(r.bound_true, np.float64).reshape(r.bound_true.shape[0], -1).mean(1)
               for name, r in suite.items()}
    out = {name: np.broadcast_to(v, (n,)) if shared_map else v for name, v in per_map.items()}
    if ss is not None:
        out[SENSE_AND_SEARCH] = np.asarray(ss.bounds[-1], np.float64)
    oracle_st = np.asarray(suite[ORACLE].stations)
    oracle_st = np.broadcast_to(oracle_st, (n,) + oracle_st.shape[1:]) if shared_map else oracle_st
    return out, oracle_st, None if ss is None else np.asarray(ss.stations)


def _map_for(run_config: TrainConfig, path) -> World:
    """A user's map for this run (a one-line UsageError naming the field otherwise)."""
    declared = read_map(path).n_stations
    if declared is not None and declared != run_config.env.n_stations:
        raise UsageError(f"n_stations: the map {path} is for {declared} stations, the run has "
                         f"{run_config.env.n_stations}")
    world = World.from_file(path)
    if world.n_emitters != run_config.env.n_emitters:
        raise UsageError(f"n_emitters: the map {path} has {world.n_emitters} emitter(s), the run was trained "
                         f"for {run_config.env.n_emitters}")
    return world


AGENTS, RANDOM_POLICY = "agents", "random policy"  # evaluate_run_dir's names beside the baselines


def evaluate_run_dir(run_dir: str, out: str, *, step: Optional[int] = None, episodes: Optional[int] = None,
                     map_path: Optional[str] = None, baselines: bool = True,
                     budget: SuiteBudget = EVALUATE_BUDGET, fast_compile: bool = False) -> dict:
    """Evaluate a training run directory (``python -m dpdjax.evaluate``): the greedy and random
    policies, and (``baselines``) the oracle and the baselines of :func:`baseline_bounds`
    (``budget``; ``fast_compile``: XLA at optimisation level 0, for tests).

    Episodes: with ``map_path`` (a map file, :mod:`dpdjax.maps`), ``episodes`` (default: the
    run's ``eval_episodes``) starts on that one map; without it, the run's evaluation episodes
    (the held-out maps of a ``random_worlds`` run, one per episode; else the default map), or
    the first ``episodes`` of that many.

    Writes ``out/evaluation.json``: the :func:`summarize` fields plus ``n_episodes``, ``run``,
    ``step``, ``seed``, ``preset``, ``map``, and with ``baselines`` ``oracle_bound_m`` (the
    oracle's mean bound), ``ratio_to_oracle`` (the policy's final bound over the oracle's,
    per map, then mean over episodes), ``baselines`` (name -> mean final bound, m),
    ``baseline_ratios`` (name -> mean ratio to the oracle), ``baseline_budget``,
    ``ratio_to_oracle_se`` (its standard error over episodes), ``minus_agents`` (name -> the
    method's ratio minus the policy's, paired by episode: ``difference``, ``standard_error``;
    the baselines and ``"random policy"``) and ``per_episode_ratios`` (``"agents"``,
    ``"random policy"`` and each baseline -> the [n] ratios to the oracle, episode by episode); and
    ``out/evaluation.png`` (the first episode's map, greedy trajectories of up to 8 episodes
    on it, and the oracle's geometry). Returns the JSON dict.
    """
    run = read_run(run_dir, step)
    n = run.config.eval_episodes if episodes is None else episodes
    config = dataclasses.replace(run.config, eval_episodes=n)
    if map_path is not None:
        env_params = broadcast_world(_map_for(run.config, map_path), n)
    else:
        env_params = eval_env_params(config)
    key = jax.random.PRNGKey(config.eval_seed)
    greedy, rand = jax.device_get(evaluate(config, run.runner.policy, env_params, key))
    result = dict(summarize(greedy, rand), n_episodes=n, run=str(run_dir), step=run.step, seed=run.seed,
                  preset=run.preset, map=None if map_path is None else str(map_path))
    world = jax.tree.map(lambda x: x[0], env_params.world)
    stations = np.asarray(greedy.stations)  # [T, N, L, 2]
    same_map = [i for i in range(n) if map_path is not None or not config.random_worlds or i == 0][:8]
    geometries = {}
    if baselines:
        shared = map_path is not None or not config.random_worlds
        bounds, oracle_st, _ = baseline_bounds(config, env_params.world, key, shared_map=shared, budget=budget,
                                               fast_compile=fast_compile)
        oracle = bounds[ORACLE]
        final = np.asarray(greedy.bounds[-1], np.float64)
        ratios = {AGENTS: final / oracle, RANDOM_POLICY: np.asarray(rand.bounds[-1], np.float64) / oracle,
                  **{k: np.asarray(v, np.float64) / oracle for k, v in bounds.items()}}
        result.update(oracle_bound_m=float(oracle.mean()), ratio_to_oracle=float(ratios[AGENTS].mean()),
                      baselines={k: float(v.mean()) for k, v in bounds.items()},
                      baseline_ratios={k: float(ratios[k].mean()) for k in bounds},
                      random_policy_ratio=float(ratios[RANDOM_POLICY].mean()),
                      baseline_budget=dataclasses.asdict(budget),
                      ratio_to_oracle_se=standard_error(ratios[AGENTS]),
                      minus_agents={k: dict(difference=float((r - ratios[AGENTS]).mean()),
                                            standard_error=standard_error(r - ratios[AGENTS]))
                                    for k, r in ratios.items() if k != AGENTS},
                      per_episode_ratios={k: [float(x) for x in r] for k, r in ratios.items()})
        geometries = {"oracle geometry": oracle_st[0]}
    os.makedirs(out, exist_ok=True)
    save_map(os.path.join(out, "evaluation.png"), world,
             trajectories={f"episode {i}": stations[:, i] for i in same_map}, geometries=geometries,
             title=f"{run.preset}, seed {run.seed}, update {run.step}: greedy trajectories"
                   + ("" if map_path is None else f" on {os.path.basename(str(map_path))}"))
    atomic_write_json(os.path.join(out, "evaluation.json"), result)
    return result
