"""The trained agents of the experiments, as :class:`TrainedRun` records, whatever their source.

Three variants: ``comm`` (with messages), ``naive`` (no message) and ``comm_noib`` (messages
trained without the information-bottleneck term, ``HParams(ib_lambda=0)``).

* quick preset: :func:`quick_runs` trains comm and naive for every seed and comm_noib for the
  first, vmapped over (seed, HParams), and caches them under ``CACHE/quick-<digest>`` (the
  digest of the training config, the seeds and every variant's HParams).
* paper preset: run directories ``RUNS/{training}_{comm,naive}_s{seed}`` (``python -m dpdjax.train
  --preset {training}``; ``training`` is the experiment preset's training preset: paper, or
  general for :mod:`experiments.generalization`) and ``CACHE/{training}_comm_noib_s{seed}``; a
  missing or unfinished one is trained or resumed with :func:`dpdjax.training_run.train_run`
  (:func:`train_run_dir`).
* saved policies: the deployed policies that :mod:`experiments.generalist_curves` writes beside
  its outputs (``DIR/generalist_curves_<training>[_naive]_s<seed>.msgpack``), read back by
  :func:`load_policy` and, as TrainedRun records of both variants, by :func:`policy_runs`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from dpdjax.config import PRESETS, HParams, TrainConfig, config_from_dict, config_to_dict, hparams_from_dict, hparams_to_dict
from dpdjax.errors import UsageError
from dpdjax.runio import (CHECKPOINTS, SUMMARY_FILE, atomic_write_json, jsonable, metrics_arrays, read_run,
                          normalize_run_config, read_run_config, run_config)
from dpdjax.signals import interruptible, signal_name
from dpdjax.timing import timed
from dpdjax.train import make_train
from dpdjax.training_run import Stopped, train_run
from experiments.presets import ExperimentPreset

# variant -> (sends messages, HParams overrides on the preset's)
VARIANTS: Dict[str, Tuple[bool, Dict[str, float]]] = {
    "comm": (True, {}),
    "naive": (False, {}),
    "comm_noib": (True, {"ib_lambda": 0.0}),
}
VARIANT_LABELS = {"comm": "agents with messages", "naive": "naive agents",
                  "comm_noib": "agents with messages, no IB term"}


@dataclasses.dataclass
class TrainedRun:
    """One trained policy.

    Attributes:
      variant: "comm", "naive" or "comm_noib".
      seed: training seed (``PRNGKey(seed)``).
      config: its TrainConfig.
      hparams: the HParams it was trained with.
      params: network parameters (``RunnerState.params``).
      metrics: per-update training metrics, name -> [n_updates] (``update_step``'s dict).
      train_wall_s: training wall time, s (for vmapped quick runs: the batch's, shared).
      source: run directory or cache file.
      summary: the run directory's summary.json, when there is one.
    """

    variant: str
    seed: int
    config: TrainConfig
    hparams: HParams
    params: Any
    metrics: Dict[str, np.ndarray]
    train_wall_s: float
    source: str
    summary: Optional[dict] = None


def variant_config(preset: ExperimentPreset, variant: str) -> TrainConfig:
    """The TrainConfig of a variant: the preset's, with or without messages."""
    return dataclasses.replace(preset.train, comm=VARIANTS[variant][0])


def variant_hparams(preset: ExperimentPreset, variant: str) -> HParams:
    """The HParams of a variant: the preset's, with the variant's overrides."""
    return preset.hparams.replace(**VARIANTS[variant][1])


# ---------------------------------------------------------------------------------------
# QUICK PRESET: VMAPPED OVER SEEDS, CACHED
# ---------------------------------------------------------------------------------------
def quick_cache_dir(preset: ExperimentPreset, cache: Path) -> Path:
    """CACHE/quick-<digest>: the digest of the training config, the seeds and every variant's HParams."""
    key = dict(train=config_to_dict(preset.train), seeds=preset.seeds,
               variants={v: hparams_to_dict(variant_hparams(preset, v)) for v in VARIANTS})
    digest = hashlib.sha256(json.dumps(jsonable(key), sort_keys=True).encode()).hexdigest()[:12]
    return Path(cache) / f"quick-{digest}"


def quick_runs(preset: ExperimentPreset, cache: Path) -> Dict[str, List[TrainedRun]]:
    """The quick preset's trained runs, cached: comm and naive for every seed, comm_noib for
    the first seed. Trains what is missing: comm and comm_noib in one call vmapped over
    (seed, hparams), naive in another."""
    d = quick_cache_dir(preset, cache)
    wanted = {"comm": preset.seeds, "naive": preset.seeds, "comm_noib": preset.seeds[:1]}
    done = d / "done.json"
    if not done.exists():
        d.mkdir(parents=True, exist_ok=True)
        groups = {True: [(v, s) for v in ("comm", "comm_noib") for s in wanted[v]],
                  False: [("naive", s) for s in wanted["naive"]]}
        walls = {}
        for comm, members in groups.items():
            config = dataclasses.replace(preset.train, comm=comm)
            keys = jnp.stack([jax.random.PRNGKey(s) for _, s in members])
            hps = [variant_hparams(preset, v) for v, _ in members]
            hp = jax.tree.map(lambda *x: jnp.asarray(x, jnp.float32), *hps)
            (runner, metrics), c_s, r_s = timed(("train", config), jax.vmap(make_train(config)), (keys, hp),
                                                fast=preset.fast_compile)
            for i, (v, s) in enumerate(members):
                params = jax.device_get(jax.tree.map(lambda x: x[i], runner.policy))
                (d / f"{v}_s{s}.msgpack").write_bytes(serialization.msgpack_serialize(params))
                np.savez(d / f"{v}_s{s}_metrics.npz", **{k: np.asarray(m[i]) for k, m in metrics.items()})
            walls[str(comm)] = dict(compile_s=c_s, run_s=r_s)
        atomic_write_json(done, dict(train=config_to_dict(preset.train), seeds=preset.seeds, walls=walls))
    walls = json.loads(done.read_text())["walls"]
    out = {}
    for v, seeds in wanted.items():
        config, hp = variant_config(preset, v), variant_hparams(preset, v)
        w = walls[str(config.comm)]
        out[v] = []
        for s in seeds:
            params = serialization.msgpack_restore((d / f"{v}_s{s}.msgpack").read_bytes())
            with np.load(d / f"{v}_s{s}_metrics.npz") as z:
                metrics = {k: z[k] for k in z.files}
            out[v].append(TrainedRun(variant=v, seed=s, config=config, hparams=hp, params=params,
                                     metrics=metrics, train_wall_s=w["compile_s"] + w["run_s"],
                                     source=str(d / f"{v}_s{s}.msgpack")))
    return out


# ---------------------------------------------------------------------------------------
# SAVED POLICIES (experiments.generalist_curves)
# ---------------------------------------------------------------------------------------
CURVES_EXPERIMENT = "generalist_curves"  # the experiment that saves them (its NAME)


def load_policy(json_path: Path, seed: int) -> Tuple[TrainConfig, dict]:
    """The deployed policy of ``seed`` written beside an output ``json_path`` of
    :mod:`experiments.generalist_curves`: (its training config, with ``eval_episodes`` the
    experiment's map count and the variant's ``comm``, ready for
    :func:`dpdjax.evaluation.evaluate`; its parameters)."""
    json_path = Path(json_path)
    r = json.loads(json_path.read_text())
    path = json_path.with_name(f"{json_path.stem}_s{seed}.msgpack")
    if r.get("experiment") != CURVES_EXPERIMENT or not path.exists():
        raise UsageError(f"{json_path}: no {CURVES_EXPERIMENT} policy of seed {seed} beside it ({path.name})")
    config = config_from_dict(r["training_config"])
    config = dataclasses.replace(config, eval_episodes=r["n_maps"], comm=config.comm and not r["naive"],
                                 n_updates=config.n_updates if r["updates"] is None else r["updates"])
    return config, serialization.msgpack_restore(path.read_bytes())


def same_training(output: dict, training: str) -> bool:
    """Whether a :mod:`experiments.generalist_curves` output was trained by preset ``training``
    as it is now: with that preset's TrainConfig and HParams, under its name or another (a preset
    renamed or defined twice trains the same program, e.g. ``general`` and
    ``general_pipelined``). An output saved under the name before the preset's recipe changed
    (``general`` was ``general_long_final``'s recipe until 2026-12-25) is not; one that records
    no config (an older format) is judged by its name alone."""
    if "training_config" not in output or "training_hparams" not in output:
        return output.get("training") == training
    try:
        config = config_from_dict(output["training_config"])
        hp = hparams_from_dict(output["training_hparams"])
    except (KeyError, TypeError, ValueError):
        return False
    return config == PRESETS[training].config and hp == PRESETS[training].hparams


def policy_runs(paths: Sequence[str], training: str, flag: str = "--policies") -> Dict[str, List[TrainedRun]]:
    """The policies saved beside outputs ``paths`` of :mod:`experiments.generalist_curves` as
    TrainedRun records, variant -> runs in seed order: ``comm`` from outputs with messages,
    ``naive`` from ``--naive`` ones. Every output must be of the training preset ``training``
    (:func:`same_training`) and hold a saved policy for each of its seeds; a seed may appear
    once per variant. Their ``metrics`` are empty (the curves hold the training metric at the
    scored updates) and ``train_wall_s`` is the training time the curve recorded. A UsageError
    names ``flag``."""
    found: Dict[str, Dict[int, TrainedRun]] = {"comm": {}, "naive": {}}
    for path in paths:
        try:
            r = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise UsageError(f"{flag}: cannot read {path}: {e}") from None
        if r.get("experiment") != CURVES_EXPERIMENT or not same_training(r, training):
            raise UsageError(f"{flag}: {path} is not a {CURVES_EXPERIMENT} output of --training {training}")
        variant = "naive" if r.get("naive", False) else "comm"
        hp = hparams_from_dict(r["training_hparams"])
        for c in r["curves"]:
            seed = int(c["seed"])
            if seed in found[variant]:
                raise UsageError(f"{flag}: seed {seed} of the {VARIANT_LABELS[variant]} twice "
                                 f"({found[variant][seed].source} and {path})")
            try:
                config, params = load_policy(Path(path), seed)
            except UsageError as e:
                raise UsageError(f"{flag}: {e}") from None
            found[variant][seed] = TrainedRun(
                variant=variant, seed=seed, config=config, hparams=hp, params=params, metrics={},
                train_wall_s=float(c["train_wall_s"]),
                source=str(Path(path).with_name(f"{Path(path).stem}_s{seed}.msgpack")))
    for variant, runs in found.items():
        if not runs:
            raise UsageError(f"{flag}: no saved policy of the {VARIANT_LABELS[variant]} "
                             f"(give outputs of --training {training}{' --naive' if variant == 'naive' else ''})")
    return {v: [runs[s] for s in sorted(runs)] for v, runs in found.items()}


# ---------------------------------------------------------------------------------------
# PAPER PRESET: RUN DIRECTORIES
# ---------------------------------------------------------------------------------------
def load_trained(directory: Path, variant: str) -> TrainedRun:
    """A training run directory (``python -m dpdjax.train`` or :func:`train_run_dir`), its
    latest checkpoint, with the HParams recorded in its config.json."""
    run = read_run(str(directory))
    summary = run.summary
    wall = summary["wall_time_s"] if summary and "wall_time_s" in summary else sum(r["wall_s"] for r in run.metrics)
    return TrainedRun(variant=variant, seed=run.seed, config=run.config, hparams=run.hparams,
                      params=run.runner.policy, metrics=metrics_arrays(run.metrics), train_wall_s=float(wall),
                      source=str(directory), summary=summary)


def _guard_in_progress(directory: Path, quiet_minutes: float = 15.0) -> None:
    """Refuse to touch a run another process is still writing (no summary, recent files)."""
    newest = max((p.stat().st_mtime for p in directory.rglob("*")), default=0.0)
    if time.time() - newest < quiet_minutes * 60:
        raise RuntimeError(f"{directory} has no summary.json but was written {time.time() - newest:.0f} s ago: "
                           "a training run seems to be in progress; wait for it or choose other --seeds")


def train_run_dir(directory: Path, config: TrainConfig, hparams: HParams, seed: int, *, preset: str) -> None:
    """Train ``config`` with ``hparams`` into a run directory (:func:`dpdjax.training_run.train_run`:
    checkpoints per chunk, metrics.jsonl, summary.json); resumes from the latest checkpoint,
    refuses a directory another process is writing, and does nothing if summary.json exists
    (a finished run of another config or HParams is refused)."""
    directory = Path(directory)
    if (directory / SUMMARY_FILE).exists():
        if normalize_run_config(read_run_config(str(directory))) != run_config(config, hparams, preset=preset, seed=seed):
            raise RuntimeError(f"{directory} holds a finished run of another config or HParams; "
                               "move it away or use another --runs / --cache")
        return
    resume = (directory / CHECKPOINTS).is_dir() and any((directory / CHECKPOINTS).iterdir())
    if directory.exists():
        _guard_in_progress(directory)
    with interruptible() as guard:
        try:
            train_run(str(directory), config, hparams, preset=preset, seed=seed, resume=resume, progress=False,
                      guard=guard)
        except Stopped as s:
            raise SystemExit(f"stopped by {signal_name(s.signum)} after update {s.update} of {directory}; "
                             "the same command resumes it") from None


def paper_run(preset: ExperimentPreset, variant: str, seed: int, *, runs: Path, cache: Path) -> TrainedRun:
    """RUNS/{training}_{comm,naive}_s{seed} or CACHE/{training}_comm_noib_s{seed} (``training``:
    the preset's training preset, e.g. paper_comm_s0), trained or resumed if it has no summary.json."""
    directory = Path(cache if variant == "comm_noib" else runs) / f"{preset.training}_{variant}_s{seed}"
    if not (directory / SUMMARY_FILE).exists():
        overrides = VARIANTS[variant][1]
        what = f"HParams({', '.join(f'{k}={v:g}' for k, v in overrides.items())}); " if overrides else ""
        print(f"training {directory} ({what}{PRESETS[preset.training].description}; resumable)", flush=True)
    train_run_dir(directory, variant_config(preset, variant), variant_hparams(preset, variant), seed,
                  preset=preset.training)
    return load_trained(directory, variant)


def trained_runs(preset: ExperimentPreset, variant: str, seeds: Sequence[int], *, runs: Path,
                 cache: Path) -> List[TrainedRun]:
    """The runs of one variant for the given seeds (quick: the cache; paper: run directories)."""
    if preset.name == "quick":
        have = {r.seed: r for r in quick_runs(preset, cache)[variant]}
        missing = [s for s in seeds if s not in have]
        if missing:
            raise ValueError(f"quick preset has {variant} seeds {sorted(have)}, not {missing}")
        return [have[s] for s in seeds]
    return [paper_run(preset, variant, s, runs=runs, cache=cache) for s in seeds]
