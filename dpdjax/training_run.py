"""One training run in a directory: jitted chunks of updates with an orbax checkpoint after each,
resume, a progress bar, clean stops on SIGINT/SIGTERM, and the final evaluation and summary.

:func:`train_run` is what ``python -m dpdjax.train`` calls; experiments call it too. The files
it writes are described in :mod:`dpdjax.runio`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from typing import Optional

import jax
import numpy as np
from tqdm import tqdm

from dpdjax.config import HParams, TrainConfig
from dpdjax.errors import Interrupted, UsageError
from dpdjax.evaluation import evaluate, summarize
from dpdjax.plotting import plot_learning_curve
from dpdjax.runio import (CHECKPOINTS, CONFIG_FILE, METRICS_FILE, SUMMARY_FILE, atomic_write_json, checkpoint_manager,
                          normalize_run_config, params_digest, read_metrics, read_run_config, restore_latest,
                          run_config, save_checkpoint, write_metrics)
from dpdjax.sharding import episode_mesh, replicate, to_host
from dpdjax.signals import Guard
from dpdjax.stages import chunk_for, on_first_device, pipeline_devices, stages_for
from dpdjax.train import init_runner, make_components


@dataclasses.dataclass
class Stopped(Exception):
    """A run ended by a signal after ``update`` updates; ``checkpoint`` is the newest one on
    disk (None if none was written yet)."""

    signum: int
    update: int
    checkpoint: Optional[str]


class Progress:
    """A tqdm bar that every update moves from inside the compiled chunk (the trainer's
    ``report`` callback), showing the update's training-rollout bound and return and the
    env-steps/s since the previous update."""

    def __init__(self, config: TrainConfig, start_update: int, desc: str):
        self.steps_per_update = config.env_steps_per_update
        self.bar = tqdm(total=config.n_updates, initial=start_update, unit="upd", dynamic_ncols=True, desc=desc)
        self.done, self.t = start_update, time.perf_counter()

    def on_update(self, update, final_bound, episode_return) -> None:
        update = int(update)
        if update <= self.done:  # callbacks are unordered: keep the bar monotone
            return
        now = time.perf_counter()
        rate = (update - self.done) * self.steps_per_update / max(now - self.t, 1e-9)
        self.bar.update(update - self.done)
        self.done, self.t = update, now
        self.bar.set_postfix({"env-steps/s": f"{rate:,.0f}", "bound": f"{float(final_bound):.2f} m",
                              "return": f"{float(episode_return):.1f}"}, refresh=False)

    def on_chunk(self, update: int) -> None:
        """After a chunk's checkpoint: the bar at ``update`` whatever callbacks arrived."""
        if update > self.done:
            self.bar.update(update - self.done)
            self.done = update

    def close(self) -> None:
        self.bar.close()


def _check_directory(out: str, cfg_json: dict, resume: bool) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out: {out} exists and is not a directory")
    cfg_path = os.path.join(out, CONFIG_FILE)
    ckpt_dir = os.path.join(out, CHECKPOINTS)
    if resume:
        if not os.path.exists(cfg_path):
            raise UsageError(f"--resume: {cfg_path} not found (nothing to resume)")
        saved = normalize_run_config(read_run_config(out))
        if saved != cfg_json:
            diff = sorted(k for k in set(saved) | set(cfg_json) if saved.get(k) != cfg_json.get(k))
            raise UsageError(f"--resume: {out} was written with another config (differs in {diff}); "
                             "use a new --out or the same flags")
    elif os.path.exists(ckpt_dir) and os.listdir(ckpt_dir):
        raise UsageError(f"--out: {out} already holds a run; pass --resume or choose a new directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {out}: {e.strerror}") from None


def train_run(out: str, config: TrainConfig, hparams: HParams, *, preset: str, seed: int, resume: bool = False,
              progress: bool = True, n_devices: Optional[int] = None, guard: Optional[Guard] = None) -> dict:
    """Train ``config`` with ``hparams`` from ``PRNGKey(seed)`` into the directory ``out`` and
    return the summary (also written to ``out/summary.json``).

    Args:
      out: the run directory (created). Without ``resume`` it must hold no checkpoint.
      config, hparams: what to train (recorded in config.json with ``preset`` and ``seed``;
        ``resume`` refuses a directory written with anything else).
      preset: the preset's name, recorded (and shown on the progress bar).
      resume: continue from the newest readable checkpoint.
      progress: show a progress bar (tqdm), moved by every update (:class:`Progress`).
      n_devices: split episodes over this many devices (default: all visible). A config with
        ``pipeline`` splits no episodes (``n_devices`` must be left out or 1): its updates run
        their two halves on the first two devices when two are visible (:mod:`dpdjax.stages`),
        else one after the other on one.
      guard: a :class:`~dpdjax.signals.Guard` of the caller's :func:`~dpdjax.signals.interruptible`
        block: checkpoint writes are then never cut, and a signal raises :class:`Stopped`
        naming the last checkpoint.
    """
    if config.pipeline and n_devices not in (None, 1):
        raise UsageError(f"--devices: a pipelined config (pipeline=True) splits no episodes over devices; "
                         f"leave --devices out, got {n_devices}")
    n_dev = (1 if config.pipeline else jax.device_count()) if n_devices is None else n_devices
    if not 1 <= n_dev <= jax.device_count():
        raise UsageError(f"--devices: must be in [1, {jax.device_count()}], got {n_dev}")
    cfg_json = run_config(config, hparams, preset=preset, seed=seed)
    _check_directory(out, cfg_json, resume)
    atomic_write_json(os.path.join(out, CONFIG_FILE), cfg_json)

    mesh = episode_mesh(n_dev) if n_dev > 1 else None
    stages = stages_for(config)
    primary = jax.process_index() == 0
    parts = make_components(config, mesh)
    runner = replicate(init_runner(parts, jax.random.PRNGKey(seed), hparams), mesh)
    manager = checkpoint_manager(os.path.join(out, CHECKPOINTS))
    rows = []
    if resume:
        step, runner = restore_latest(manager, runner)
        rows = read_metrics(os.path.join(out, METRICS_FILE), step)
    if stages is not None:
        runner = replicate(runner, stages)

    try:
        return _train_and_evaluate(out, config, hparams, preset=preset, seed=seed, runner=runner, rows=rows,
                                   manager=manager, mesh=mesh, n_dev=n_dev, primary=primary, progress=progress,
                                   guard=guard, cfg_json=cfg_json, stages=stages)
    except Interrupted as e:
        manager.reload()
        latest = manager.latest_step()
        raise Stopped(signum=e.signum, update=int(latest or 0),
                      checkpoint=None if latest is None else os.path.join(out, CHECKPOINTS, str(latest))) from None


def _train_and_evaluate(out, config, hparams, *, preset, seed, runner, rows, manager, mesh, n_dev, primary, progress,
                        guard, cfg_json, stages=None) -> dict:
    metrics_path = os.path.join(out, METRICS_FILE)
    start_update = int(runner.update)
    bar = Progress(config, start_update, f"{preset}{'' if config.comm else ' (naive)'}") if progress else None
    report = bar.on_update if bar is not None else None
    chunk_of = lambda n: chunk_for(config, n, stages, report, mesh)
    chunk = chunk_of(config.chunk_updates)
    last = config.n_updates % config.chunk_updates
    last_chunk = chunk_of(last) if last else chunk
    critical = guard.critical if guard is not None else contextlib.nullcontext
    t_start = time.perf_counter()
    wall_prev = sum(r["wall_s"] for r in rows)
    try:
        while int(runner.update) < config.n_updates:
            remaining = config.n_updates - int(runner.update)
            fn = chunk if remaining >= config.chunk_updates else last_chunk
            t0 = time.perf_counter()
            new_runner, metrics = fn(runner, hparams)
            metrics = to_host(metrics)
            wall = time.perf_counter() - t0
            with critical():  # the chunk is kept whole (checkpoint + its metrics row) or not at all
                runner = new_runner
                n_done = int(runner.update)
                n_chunk = len(metrics["final_bound"])
                row = dict(update_end=n_done, updates=n_chunk, wall_s=wall,
                           env_steps=n_done * config.env_steps_per_update,
                           env_steps_per_s=n_chunk * config.env_steps_per_update / wall,
                           **{k: np.asarray(v).tolist() for k, v in metrics.items()})
                rows.append(row)
                if primary:
                    write_metrics(metrics_path, rows)
                save_checkpoint(manager, n_done, runner)
            if bar is not None:
                bar.on_chunk(n_done)
    finally:
        if bar is not None:
            bar.close()
    train_wall = wall_prev + time.perf_counter() - t_start

    # EVALUATION on fixed starts: trained (greedy), random policy, initial geometry.
    t0 = time.perf_counter()
    policy = on_first_device(runner.policy, stages)
    greedy, rand = to_host(evaluate(config, policy, mesh=mesh))
    summary = dict(
        summarize(greedy, rand),
        params_digest=params_digest(to_host(runner.params)),
        wall_time_s=train_wall,
        eval_wall_s=time.perf_counter() - t0,
        env_steps=int(runner.update) * config.env_steps_per_update,
        updates=int(runner.update),
        device=str(jax.devices()[0]),
        n_devices=n_dev,
        pipeline_devices=pipeline_devices(config, stages),
        config=cfg_json,
    )
    if not primary:  # multi-host: process 0 writes the files
        return summary
    with critical():
        np.savez_compressed(os.path.join(out, "eval_trajectories.npz"), stations=np.asarray(greedy.stations[:, :16]),
                            bounds=np.asarray(greedy.bounds), random_bounds=np.asarray(rand.bounds))
        plot_learning_curve(os.path.join(out, "learning_curve.png"), rows,
                            f"{preset} preset, seed {seed}, {'with messages' if config.comm else 'naive'}")
        atomic_write_json(os.path.join(out, SUMMARY_FILE), summary)  # last: its presence marks a finished run
    return summary

