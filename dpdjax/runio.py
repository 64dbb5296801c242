"""What a run directory holds, and how it is written and read back.

A training run directory (``python -m dpdjax.train --out DIR``) has

* ``config.json``: ``{"train": TrainConfig, "preset", "seed", "comm", "hparams"}``
  (:func:`run_config`);
* ``checkpoints/``: orbax checkpoints of the :class:`~dpdjax.train.RunnerState`, one per chunk,
  named by the update count (:func:`checkpoint_manager`, :func:`restore_latest`);
* ``metrics.jsonl``: one JSON row per chunk (:func:`read_metrics`, :func:`write_metrics`);
* ``summary.json``, ``eval_trajectories.npz``, ``learning_curve.png`` at the end.

Every file is written atomically (a temporary file, then a rename), so a killed run leaves
either the old or the new version, never half of one. :func:`load_run` reads a run back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from dpdjax.config import HParams, TrainConfig, config_from_dict, config_to_dict, hparams_from_dict, hparams_to_dict
from dpdjax.errors import UsageError
from dpdjax.train import RunnerState, init_runner, make_components

CONFIG_FILE, METRICS_FILE, SUMMARY_FILE, CHECKPOINTS = "config.json", "metrics.jsonl", "summary.json", "checkpoints"


# ---------------------------------------------------------------------------------------
# FILES
# ---------------------------------------------------------------------------------------
def jsonable(x):
    """Nested dataclasses, arrays and NumPy scalars as plain JSON values."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def atomic_write_json(path, obj, *, indent: int = 2) -> None:
    """Write ``jsonable(obj)`` to ``path`` atomically."""
    atomic_write_text(path, json.dumps(jsonable(obj), indent=indent))


def params_digest(params) -> str:
    """sha256 over the bytes of every parameter leaf, in tree order."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()


def run_config(config: TrainConfig, hparams: HParams, *, preset: str, seed: int) -> dict:
    """The content of ``config.json``: what a run trains; ``--resume`` refuses any other."""
    return dict(train=config_to_dict(config), preset=preset, seed=seed, comm=config.comm,
                hparams=hparams_to_dict(hparams))


def normalize_run_config(saved: dict) -> dict:
    """A stored config.json in today's form: fields added since it was written take their
    defaults, so comparing two runs' configs compares what they train."""
    return run_config(config_from_dict(saved["train"]), hparams_from_dict(saved.get("hparams", {})),
                      preset=saved["preset"], seed=saved["seed"])


# ---------------------------------------------------------------------------------------
# METRICS
# ---------------------------------------------------------------------------------------
def read_metrics(path, max_update: Optional[int] = None) -> list:
    """The rows of ``metrics.jsonl`` up to ``max_update`` (a line cut by a kill ends the read)."""
    rows = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line cut by a kill: everything after it is redone
                if max_update is None or row["update_end"] <= max_update:
                    rows.append(row)
    return rows


def write_metrics(path, rows) -> None:
    """Rewrite ``metrics.jsonl`` atomically with ``rows``."""
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def metrics_arrays(rows) -> dict:
    """Per-update series from metrics rows: name -> [n_updates] float64."""
    keys = [k for k, v in rows[0].items() if isinstance(v, list)]
    return {k: np.concatenate([np.asarray(r[k], np.float64) for r in rows]) for k in keys}


# ---------------------------------------------------------------------------------------
# CHECKPOINTS
# ---------------------------------------------------------------------------------------
def checkpoint_manager(directory) -> ocp.CheckpointManager:
    """An orbax manager of ``directory`` keeping the 3 newest checkpoints, written synchronously
    (each save is a temporary directory renamed when complete)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=3, create=True, enable_async_checkpointing=False,
                                           cleanup_tmp_directories=True)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def save_checkpoint(manager: ocp.CheckpointManager, step: int, runner: RunnerState) -> None:
    manager.save(step, args=ocp.args.StandardSave(runner))
    manager.wait_until_finished()


def restore_latest(manager: ocp.CheckpointManager, abstract_state):
    """Restore the newest readable checkpoint; fall back to older ones with a warning (and
    remove the unreadable newer ones). Returns (step, state)."""
    steps = sorted(manager.all_steps(), reverse=True)
    if not steps:
        raise UsageError(f"--resume: no checkpoint in {manager.directory}")
    for i, step in enumerate(steps):
        try:
            state = manager.restore(step, args=ocp.args.StandardRestore(abstract_state))
            if i:
                warnings.warn(f"latest checkpoint(s) {steps[:i]} unreadable; resumed from step {step} "
                              "and removed them")
                for bad in steps[:i]:
                    shutil.rmtree(os.path.join(str(manager.directory), str(bad)), ignore_errors=True)
                manager.reload()
            return step, state
        except Exception as e:  # corrupt or partial checkpoint
            warnings.warn(f"checkpoint {step} unreadable ({type(e).__name__}: {str(e)[:120]}); trying older")
    raise UsageError(f"--resume: no readable checkpoint in {manager.directory} (tried {steps})")


# ---------------------------------------------------------------------------------------
# READING A RUN BACK
# ---------------------------------------------------------------------------------------
@dataclasses.dataclass
class Run:
    """A training run read back from its directory.

    Attributes:
      directory: the run directory.
      config: its :class:`~dpdjax.config.TrainConfig`.
      hparams: the :class:`~dpdjax.config.HParams` it trained with.
      runner: the restored :class:`~dpdjax.train.RunnerState` (``runner.policy``: the parameters to evaluate).
      step: the checkpoint's update count.
      seed, preset, comm: from config.json.
      metrics: the metrics rows up to ``step``.
      summary: summary.json, or None for an unfinished run.
    """

    directory: str
    config: TrainConfig
    hparams: HParams
    runner: Any
    step: int
    seed: int
    preset: str
    comm: bool
    metrics: list
    summary: Optional[dict]


def read_run_config(directory) -> dict:
    """config.json of a run directory (a UsageError naming the path if there is none)."""
    path = os.path.join(directory, CONFIG_FILE)
    if not os.path.exists(path):
        raise UsageError(f"run directory: {path} not found")
    with open(path) as f:
        return json.load(f)


def read_run(directory, step: Optional[int] = None) -> Run:
    """Read a run directory: config, HParams, the checkpoint at ``step`` (default: the latest
    readable one), its metrics and summary."""
    saved = read_run_config(directory)
    config = config_from_dict(saved["train"])
    hparams = hparams_from_dict(saved.get("hparams", {}))
    abstract = init_runner(make_components(config), jax.random.PRNGKey(saved["seed"]), HParams())
    manager = checkpoint_manager(os.path.join(directory, CHECKPOINTS))
    if step is None:
        step, runner = restore_latest(manager, abstract)
    else:
        if step not in manager.all_steps():
            raise UsageError(f"step: no checkpoint {step} in {directory} (have {sorted(manager.all_steps())})")
        runner = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    runner = jax.device_get(runner)  # host arrays: evaluate() then reuses the program a training run compiled
    rows = read_metrics(os.path.join(directory, METRICS_FILE), step)
    summary_path = Path(directory) / SUMMARY_FILE
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    return Run(directory=str(directory), config=config, hparams=hparams, runner=runner, step=int(step),
               seed=int(saved["seed"]), preset=saved["preset"], comm=bool(saved["comm"]), metrics=rows,
               summary=summary)


def load_run(directory, step: Optional[int] = None):
    """Load a training run written by ``python -m dpdjax.train``.

    Args:
      directory: the run's ``--out`` directory.
      step: the checkpoint (update count) to load; default the latest readable one.

    Returns:
      (config, runner, meta): the :class:`~dpdjax.config.TrainConfig`, the restored
      :class:`~dpdjax.train.RunnerState` (``runner.policy`` are the parameters to evaluate) and
      a dict with ``step``, ``seed``, ``preset``, ``comm``, ``hparams`` (the
      :class:`~dpdjax.config.HParams` it was trained with) and the metrics rows read so far.

    Example:
      >>> config, runner, meta = load_run("runs/paper")
      >>> traj, rand = evaluate(config, runner.policy)
    """
    run = read_run(directory, step)
    return run.config, run.runner, dict(step=run.step, seed=run.seed, preset=run.preset, comm=run.comm,
                                        hparams=run.hparams, metrics=run.metrics)
