"""A pipelined update on two devices: this update's learning beside the next update's rollout.

With ``TrainConfig.pipeline`` an update learns from the rollout that the update before it
collected and collects its own for the next (:func:`dpdjax.train.update_step`), so its two
halves share no data. Here they run at the same time: a 1-D mesh of two devices (axis
``"stages"``), every array replicated on both, and inside :func:`jax.shard_map` device 0 runs
:func:`dpdjax.train.rollout` while device 1 runs :func:`dpdjax.train.learn`; one
``ppermute`` then hands the rollout to the learner and the new parameters to the rollout, and
both devices go on with the same runner. The loop over updates is still one jitted
``lax.scan`` (:func:`dpdjax.train.run_updates`).

On a CPU the two devices are XLA host devices that share the machine's cores. The training
update is a chain of many small operations that leave cores idle, so two chains side by side
fill them: ``general``'s update takes 0.69-0.77x the wall on 2 cores (docs/design.md section 7,
"Pipelined updates"). The result is the one-device program of the same config to rounding
(``tests/test_stages.py``). Host devices must be asked for before JAX starts its backends:
``python -m dpdjax.train`` does so for a preset with ``pipeline`` (:func:`request_cpu_devices`);
elsewhere set ``jax.config.update("jax_num_cpu_devices", 2)`` right after ``import jax``.
"""

from __future__ import annotations

import os
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from dpdjax.config import PRESETS, HParams, TrainConfig
from dpdjax.train import SAMPLE, Components, RunnerState, advance, learn, make_components, rollout, run_updates
from dpdjax.train import make_chunk as train_make_chunk

STAGES = "stages"  # the mesh axis: device 0 collects rollouts, device 1 learns
N_STAGES = 2


def stage_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """The two-device mesh of the pipeline (the first two of ``devices``, default all)."""
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) < N_STAGES:
        raise ValueError(f"pipeline: the two stages need {N_STAGES} devices, {len(devices)} visible "
                         "(on a CPU: jax.config.update('jax_num_cpu_devices', 2) before JAX starts)")
    return Mesh(np.array(devices[:N_STAGES]), (STAGES,))


def stages_for(config: TrainConfig) -> Optional[Mesh]:
    """The two-stage mesh ``config`` trains on in this process: :func:`stage_mesh` for a
    pipelined config where two devices are visible, else None (the one-device program of the
    same config, equal to rounding)."""
    return stage_mesh() if config.pipeline and jax.device_count() >= N_STAGES else None


def pipeline_devices(config: TrainConfig, stages: Optional[Mesh]) -> int:
    """What a run records of how it trained: 0 (no pipeline), 1 (pipelined on one device) or 2."""
    return 0 if not config.pipeline else 1 if stages is None else N_STAGES


def chunk_for(config: TrainConfig, n_updates: int, stages: Optional[Mesh],
              report: Callable[..., None] | None = None, mesh: Optional[Mesh] = None):
    """The jitted chunk of ``n_updates`` updates that ``config`` runs here: :func:`make_chunk`
    on ``stages``, or, when ``stages`` is None, :func:`dpdjax.train.make_chunk` (episodes split
    over ``mesh`` if given)."""
    if stages is None:
        return train_make_chunk(config, n_updates, mesh, report)
    return make_chunk(config, n_updates, stages, report)


def on_first_device(tree, stages: Optional[Mesh]):
    """``tree`` on device 0 when it was trained on ``stages`` (a staged runner's arrays are
    replicated on both devices; evaluation and scoring are one-device programs)."""
    return tree if stages is None else jax.device_put(tree, stages.devices.flat[0])


def request_cpu_devices(n: int = N_STAGES) -> bool:
    """Ask JAX for ``n`` CPU (host) devices; True if it will have them.

    Only possible before JAX starts its backends; left alone (False unless they exist) when the
    backends are up, or when ``XLA_FLAGS`` already sets a host device count."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return len(jax.devices("cpu")) >= n
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backends are up: whatever devices there are stay
        return len(jax.devices("cpu")) >= n
    return True


def request_for_argv(argv: Sequence[str], flag: str = "--preset") -> bool:
    """:func:`request_cpu_devices` if the command line ``argv`` names a preset with ``pipeline``
    under ``flag`` (``--preset NAME`` or ``--preset=NAME``); what ``python -m dpdjax.train``
    (and ``python -m experiments.generalist_curves``, with ``--training``) calls first."""
    names = [b for a, b in zip(argv, argv[1:]) if a == flag] + [
        a.split("=", 1)[1] for a in argv if a.startswith(flag + "=")]
    if names and names[-1] in PRESETS and PRESETS[names[-1]].config.pipeline:
        return request_cpu_devices()
    return False


def stage_step(parts: Components, runner: RunnerState, hp: HParams):
    """One update of a pipelined config, inside :func:`jax.shard_map` over :func:`stage_mesh`:
    :func:`dpdjax.train.update_step`'s arithmetic, its halves on the two devices."""
    cfg = parts.config
    key, k_roll, k_perm = jax.random.split(runner.key, 3)
    stage = jax.lax.axis_index(STAGES)
    fresh = jax.lax.cond(stage == 0, lambda: rollout(parts, runner.params, k_roll, n_envs=cfg.n_envs, mode=SAMPLE),
                         lambda: runner.pending)
    shapes = jax.eval_shape(lambda: learn(parts, runner, runner.pending, hp, k_perm))
    idle = lambda: (runner.params, runner.opt_state,
                    jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[2]))
    learned = jax.lax.cond(stage == 1, lambda: learn(parts, runner, runner.pending, hp, k_perm), idle)
    # Device 0 sends its rollout to device 1, device 1 its parameters to device 0; each keeps
    # its own half and takes the other's, so both go on with the same runner.
    sent = jax.lax.ppermute((fresh, learned), STAGES, [(0, 1), (1, 0)])
    keep = lambda own, other, mine: jax.tree.map(lambda a, b: jnp.where(mine, a, b), own, other)
    fresh = keep(fresh, sent[0], stage == 0)
    params, opt_state, metrics = keep(learned, sent[1], stage == 1)
    return advance(parts, runner, key, params, opt_state, fresh), metrics


def make_chunk(config: TrainConfig, n_updates: int, stages: Mesh, report: Callable[..., None] | None = None):
    """A jitted ``chunk(runner, hp) -> (runner, metrics [n_updates])`` of a pipelined config with
    each update's halves on the two devices of ``stages`` (:func:`stage_mesh`); the same
    results to rounding as :func:`dpdjax.train.make_chunk` on one device (``report`` as there)."""
    if not config.pipeline:
        raise ValueError("pipeline: the staged chunk runs configs with pipeline=True")
    parts = make_components(config)
    spec = PartitionSpec()
    step = jax.shard_map(lambda r, hp: stage_step(parts, r, hp), mesh=stages, in_specs=(spec, spec),
                         out_specs=(spec, spec), check_vma=False)
    return jax.jit(lambda runner, hp: run_updates(parts, runner, hp, n_updates, report, step=step))
