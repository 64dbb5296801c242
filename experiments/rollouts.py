"""A trained run's episodes on given worlds (:func:`dpdjax.evaluation.evaluate`; the stochastic
policy, :func:`sample_run`), compiled once per shape and timed (:func:`dpdjax.timing.timed`), and
the agents' values along them."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.env import EnvParams
from dpdjax.evaluation import evaluate
from dpdjax.physics import World
from dpdjax.timing import timed
from dpdjax.train import SAMPLE, Trajectory, broadcast_world, forward_sequence, make_components, rollout
from experiments.presets import ExperimentPreset
from experiments.runs import TrainedRun


def default_worlds(n: int) -> World:
    """The default map with a leading axis of size n."""
    return broadcast_world(World.default(), n).world


def evaluate_run(preset: ExperimentPreset, run: TrainedRun, worlds: World, key=None):
    """Greedy and random-policy episodes of ``run`` on per-episode ``worlds`` ([N] batched).

    ``key`` defaults to ``PRNGKey(eval_seed)`` (the training CLI's fixed evaluation starts).
    Returns (greedy Trajectory, random Trajectory, compile_s, run_s).
    """
    n = jax.tree.leaves(worlds)[0].shape[0]
    config = dataclasses.replace(run.config, eval_episodes=n)
    key = jax.random.PRNGKey(config.eval_seed) if key is None else key
    fn = lambda params, env_params, k: evaluate(config, params, env_params, k)
    (greedy, rand), c_s, r_s = timed(("evaluate", config), fn, (run.params, EnvParams(world=worlds), key),
                                     fast=preset.fast_compile)
    return greedy, rand, c_s, r_s


def sample_run(preset: ExperimentPreset, run: TrainedRun, worlds: World, key=None) -> Trajectory:
    """Episodes of ``run``'s stochastic policy (sampled actions and messages, as in training) on
    per-episode ``worlds`` ([N] batched), from the same starts and noise as :func:`evaluate_run`
    for the same ``key`` (default ``PRNGKey(eval_seed)``). One compiled program per config."""
    n = jax.tree.leaves(worlds)[0].shape[0]
    config = dataclasses.replace(run.config, eval_episodes=n)
    key = jax.random.PRNGKey(config.eval_seed) if key is None else key
    parts = make_components(config)
    fn = lambda params, env_params, k: rollout(parts, params, k, n_envs=n, mode=SAMPLE, env_params=env_params)
    traj, _, _ = timed(("sample", config), fn, (run.params, EnvParams(world=worlds), key), fast=preset.fast_compile)
    return traj


def agent_values(preset: ExperimentPreset, run: TrainedRun, traj: Trajectory) -> np.ndarray:
    """V_i = sum_a pi_i(a) Q_i(a) along a trajectory (:func:`dpdjax.train.forward_sequence`).  -> [T, N, L]."""
    parts = make_components(run.config)

    def fn(params, traj):
        logits, q, _, _ = forward_sequence(parts, params, traj)
        return jnp.sum(jax.nn.softmax(logits) * q, -1)

    v, _, _ = timed(("values", run.config), fn, (run.params, traj), fast=preset.fast_compile)
    return np.asarray(v)
