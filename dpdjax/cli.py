"""The training script: chunked jitted training with orbax checkpoints, resume, and a summary.

    python -m dpdjax.train --preset {smoke,paper} --seed N --out DIR [--resume] [--no-comm]

Writes DIR/config.json (refused on --resume if it differs), DIR/checkpoints/ (orbax, one per
chunk), DIR/metrics.jsonl (one line per chunk), DIR/summary.json and DIR/learning_curve.png.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
import warnings
from typing import Literal, Optional

import jax
import numpy as np


@dataclasses.dataclass(frozen=True)
class Args:
    """Train the VDN/IB agents on the paper's passive-location task."""

    out: str
    """run directory (created; checkpoints, metrics, summary and plots go here)"""
    preset: Literal["smoke", "paper", "paper_random", "test"] = "paper"
    """training preset: smoke (a minute), paper (the paper's scenario, ~11 minutes on 2 cores), paper_random (the
    paper's scenario on random maps with a random emitter), test (seconds)"""
    seed: int = 0
    """PRNG seed of the run"""
    resume: bool = False
    """continue from the latest checkpoint in --out"""
    no_comm: bool = False
    """naive agents: the central station sends no message (the paper's ablation)"""
    updates: Optional[int] = None
    """override the preset's number of updates"""
    progress: bool = True
    """show a progress bar"""
    devices: Optional[int] = None
    """split the episodes over this many devices with jax.sharding (default: all visible devices)"""
    distributed: bool = False
    """multi-host: call jax.distributed.initialize() first (run the same command on every host)"""


class UsageError(Exception):
    """A bad flag, preset or path: reported in one line, exit status 2."""


def params_digest(params) -> str:
    """sha256 over the bytes of every parameter leaf, in tree order."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()


def hparams_dict(hp) -> dict:
    """HParams as JSON: field name -> float."""
    return {f.name: float(getattr(hp, f.name)) for f in dataclasses.fields(hp)}


def config_dict(config, args: Args, hparams=None) -> dict:
    """DIR/config.json: the TrainConfig, preset, seed, comm and the HParams (floats)."""
    from dpdjax.train import preset_hparams
    hp = preset_hparams(args.preset) if hparams is None else hparams
    return dict(train=_jsonable(dataclasses.asdict(config)), preset=args.preset, seed=args.seed,
                comm=not args.no_comm, hparams=hparams_dict(hp))


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _manager(directory: str):
    import orbax.checkpoint as ocp
    options = ocp.CheckpointManagerOptions(max_to_keep=3, create=True, enable_async_checkpointing=False,
                                           cleanup_tmp_directories=True)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def restore_latest(manager, abstract_state):
    """Restore the newest readable checkpoint; fall back to older ones with a warning."""
    import orbax.checkpoint as ocp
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


CLUMP_M = 500.0  # m: two stations closer than this share one position (the gaps on the 1 km ring are ~1.7 km apart)


def min_separation(stations: np.ndarray) -> np.ndarray:
    """Smallest distance between two stations of each geometry.  [..., L, 2] m -> [...] m."""
    d = np.linalg.norm(stations[..., :, None, :] - stations[..., None, :, :], axis=-1)
    L = stations.shape[-2]
    return np.min(np.where(np.eye(L, dtype=bool), np.inf, d), axis=(-1, -2))


def config_from_dict(d: dict):
    """Rebuild a :class:`~dpdjax.train.TrainConfig` from its ``dataclasses.asdict`` form
    (as stored under ``"train"`` in DIR/config.json)."""
    from dpdjax.env import EnvConfig
    from dpdjax.train import TrainConfig
    env = dict(d["env"])
    env["distances"] = tuple(env["distances"])
    return TrainConfig(**dict(d, env=EnvConfig(**env)))


def load_run(directory: str, step: Optional[int] = None):
    """Load a training run written by ``python -m dpdjax.train``.

    Args:
      directory: the run's ``--out`` directory.
      step: the checkpoint (update count) to load; default the latest readable one.

    Returns:
      (config, runner, meta): the :class:`~dpdjax.train.TrainConfig`, the restored
      :class:`~dpdjax.train.RunnerState` (``runner.params`` are the networks' parameters) and
      a dict with ``step``, ``seed``, ``preset``, ``comm``, ``hparams`` (the
      :class:`~dpdjax.train.HParams` it was trained with; defaults for runs written before
      they were recorded) and the metrics rows read so far.

    Example:
      >>> config, runner, meta = load_run("runs/paper")
      >>> traj, rand = evaluate(config, runner.params)
    """
    import orbax.checkpoint as ocp

    from dpdjax.train import HParams, init_runner, make_learner

    cfg_path = os.path.join(directory, "config.json")
    if not os.path.exists(cfg_path):
        raise UsageError(f"run directory: {cfg_path} not found")
    with open(cfg_path) as f:
        saved = json.load(f)
    config = config_from_dict(saved["train"])
    abstract = init_runner(make_learner(config), jax.random.PRNGKey(saved["seed"]), HParams())
    manager = _manager(os.path.join(directory, "checkpoints"))
    if step is None:
        step, runner = restore_latest(manager, abstract)
    else:
        if step not in manager.all_steps():
            raise UsageError(f"step: no checkpoint {step} in {directory} (have {sorted(manager.all_steps())})")
        runner = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    rows = _read_metrics(os.path.join(directory, "metrics.jsonl"), step)
    hparams = HParams(**saved.get("hparams", {}))
    return config, runner, dict(step=step, seed=saved["seed"], preset=saved["preset"], comm=saved["comm"],
                                hparams=hparams, metrics=rows)


def _read_metrics(path: str, max_update: int):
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
                if row["update_end"] <= max_update:
                    rows.append(row)
    return rows


def _write_metrics(path: str, rows):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    os.replace(tmp, path)


def plot_learning_curve(path: str, rows, title: str):
    from dpdjax.plotting import new_figure
    ret = np.concatenate([r["episode_return"] for r in rows])
    fb = np.concatenate([r["final_bound"] for r in rows])
    ib = np.concatenate([r["ib_loss"] for r in rows])
    x = np.arange(1, len(ret) + 1)
    fig = new_figure(figsize=(7, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot(x, ret)
    axes[0].set_ylabel("episode return")
    axes[1].plot(x, fb)
    axes[1].set_yscale("log")
    axes[1].set_ylabel("final bound (m)")
    axes[2].plot(x, ib)
    axes[2].set_ylabel("IB loss")
    axes[2].set_xlabel("update")
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run(args: Args, *, config=None, hparams=None) -> dict:
    """Train into ``args.out`` and return the summary (also written to DIR/summary.json).

    Args:
      args: the command line.
      config: a :class:`~dpdjax.train.TrainConfig` to train instead of the preset's (for
        experiments; ``args.preset`` is still recorded, and ``--no-comm`` / ``--updates`` still
        apply on top).
      hparams: the traced :class:`~dpdjax.train.HParams` (default: the preset's,
        :func:`~dpdjax.train.preset_hparams`); recorded in DIR/config.json, so ``--resume`` and
        :func:`load_run` get them back.
    """
    if args.distributed:  # before anything touches a device
        jax.distributed.initialize()
    import orbax.checkpoint as ocp

    from dpdjax.train import PRESETS, evaluate, init_runner, make_chunk, make_learner, preset_hparams

    if args.preset not in PRESETS:
        raise UsageError(f"--preset: must be one of {sorted(PRESETS)}, got {args.preset!r}")
    config = PRESETS[args.preset] if config is None else config
    config = dataclasses.replace(config, comm=not args.no_comm)
    hp = preset_hparams(args.preset) if hparams is None else hparams
    if args.updates is not None:
        if args.updates < 1:
            raise UsageError(f"--updates: must be >= 1, got {args.updates}")
        config = dataclasses.replace(config, n_updates=args.updates)
    n_dev = jax.device_count() if args.devices is None else args.devices
    if not 1 <= n_dev <= jax.device_count():
        raise UsageError(f"--devices: must be in [1, {jax.device_count()}], got {n_dev}")
    out = args.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out: {out} exists and is not a directory")
    cfg_path = os.path.join(out, "config.json")
    ckpt_dir = os.path.join(out, "checkpoints")
    metrics_path = os.path.join(out, "metrics.jsonl")
    cfg_json = config_dict(config, args, hp)
    if args.resume:
        if not os.path.exists(cfg_path):
            raise UsageError(f"--resume: {cfg_path} not found (nothing to resume)")
        with open(cfg_path) as f:
            saved = json.load(f)
        if saved != cfg_json:
            diff = sorted(k for k in set(saved) | set(cfg_json) if saved.get(k) != cfg_json.get(k))
            raise UsageError(f"--resume: {out} was written with another config (differs in {diff}); "
                             "use a new --out or the same flags")
    else:
        if os.path.exists(ckpt_dir) and os.listdir(ckpt_dir):
            raise UsageError(f"--out: {out} already holds a run; pass --resume or choose a new directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--out: cannot create {out}: {e.strerror}") from None
    tmp = cfg_path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(cfg_json, f, indent=2)
    os.replace(tmp, cfg_path)

    from dpdjax.sharding import episode_mesh, replicate, to_host
    mesh = episode_mesh(n_dev) if n_dev > 1 else None
    primary = jax.process_index() == 0
    learner = make_learner(config, mesh)
    runner = replicate(init_runner(learner, jax.random.PRNGKey(args.seed), hp), mesh)
    manager = _manager(ckpt_dir)
    rows = []
    if args.resume:
        step, runner = restore_latest(manager, runner)
        rows = _read_metrics(metrics_path, step)
    start_update = int(runner.update)

    chunk = make_chunk(config, config.chunk_updates, mesh)
    last = config.n_updates % config.chunk_updates
    last_chunk = make_chunk(config, last, mesh) if last else chunk
    bar = None
    if args.progress:
        from tqdm import tqdm
        bar = tqdm(total=config.n_updates, initial=start_update, unit="upd", dynamic_ncols=True,
                   desc=f"{args.preset}{'' if config.comm else ' (naive)'}")
    t_start = time.perf_counter()
    wall_prev = sum(r["wall_s"] for r in rows)
    while int(runner.update) < config.n_updates:
        remaining = config.n_updates - int(runner.update)
        fn = chunk if remaining >= config.chunk_updates else last_chunk
        t0 = time.perf_counter()
        runner, metrics = fn(runner, hp)
        metrics = to_host(metrics)
        wall = time.perf_counter() - t0
        n_done = int(runner.update)
        n_chunk = len(metrics["final_bound"])
        row = dict(update_end=n_done, updates=n_chunk, wall_s=wall,
                   env_steps=n_done * config.env_steps_per_update,
                   env_steps_per_s=n_chunk * config.env_steps_per_update / wall,
                   **{k: np.asarray(v).tolist() for k, v in metrics.items()})
        rows.append(row)
        if primary:
            _write_metrics(metrics_path, rows)
        manager.save(n_done, args=ocp.args.StandardSave(runner))  # atomic: tmp dir, then rename
        manager.wait_until_finished()
        if bar is not None:
            bar.update(n_chunk)
            bar.set_postfix({"env-steps/s": f"{row['env_steps_per_s']:,.0f}",
                             "bound": f"{np.mean(metrics['final_bound']):.2f} m",
                             "return": f"{np.mean(metrics['episode_return']):.1f}"})
    if bar is not None:
        bar.close()
    train_wall = wall_prev + time.perf_counter() - t_start

    # EVALUATION on fixed starts: trained (greedy), random policy, initial geometry.
    t0 = time.perf_counter()
    traj, rand = to_host(evaluate(config, runner.params, mesh=mesh))
    init_b = traj.prev_bounds[0]
    sep = min_separation(np.asarray(traj.stations[-1]))
    final_b = np.asarray(traj.bounds[-1])
    summary = dict(
        final_bound_m=float(final_b.mean()),
        final_bound_std_m=float(final_b.std()),
        final_bound_median_m=float(np.median(final_b)),
        random_bound_m=float(np.asarray(rand.bounds[-1]).mean()),
        initial_bound_m=float(np.asarray(init_b).mean()),
        final_stations_in_low_snr=float(np.asarray(traj.in_low_snr[-1]).mean()),
        final_min_separation_m=float(sep.mean()),
        final_clumped_fraction=float((sep < CLUMP_M).mean()),
        params_digest=params_digest(to_host(runner.params)),
        wall_time_s=train_wall,
        eval_wall_s=time.perf_counter() - t0,
        env_steps=int(runner.update) * config.env_steps_per_update,
        updates=int(runner.update),
        eval_episodes=config.eval_episodes,
        device=str(jax.devices()[0]),
        n_devices=n_dev,
        config=cfg_json,
    )
    if not primary:  # multi-host: process 0 writes the files
        return summary
    tmp = os.path.join(out, "summary.json.tmp")
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(tmp, os.path.join(out, "summary.json"))
    np.savez_compressed(os.path.join(out, "eval_trajectories.npz"), stations=np.asarray(traj.stations[:, :16]),
                        bounds=np.asarray(traj.bounds), random_bounds=np.asarray(rand.bounds))
    plot_learning_curve(os.path.join(out, "learning_curve.png"), rows,
                        f"{args.preset} preset, seed {args.seed}, {'with messages' if config.comm else 'naive'}")
    return summary


def train_main(argv=None) -> int:
    from dpdjax.cliutil import parse
    try:
        args = parse(Args, argv)
    except SystemExit as e:
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        summary = run(args)
    except (UsageError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"final bound {summary['final_bound_m']:.3f} m (random policy {summary['random_bound_m']:.3f} m, "
          f"initial {summary['initial_bound_m']:.3f} m) | {summary['env_steps']:,} env steps in "
          f"{summary['wall_time_s']:.0f} s | digest {summary['params_digest'][:12]}")
    print(f"wrote {os.path.join(args.out, 'summary.json')}, learning_curve.png, metrics.jsonl, checkpoints/")
    return 0
