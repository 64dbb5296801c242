"""The command line: ``dpdjax train|baselines|evaluate ...`` (console script ``dpdjax``).

    python -m dpdjax.train --preset {smoke,paper,...} --seed N --out DIR [--resume] [--no-comm] [--system S]
    python -m dpdjax.baselines --stations 3 --out DIR
    dpdjax evaluate --run DIR --out DIR

Every command checks every flag before any work starts (a one-line error naming the flag, exit
status 2) and stops cleanly on Ctrl-C / SIGTERM (one line, exit 130 / 143). The work itself is
in the library: :func:`dpdjax.training_run.train_run`, :mod:`dpdjax.baselines.command`,
:func:`dpdjax.evaluation.evaluate`.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import sys
from typing import Literal, Optional

import jax

from dpdjax.baselines.command import main as baselines_main
from dpdjax.cliutil import INT32_SEED, check_ranges, one_line_errors, parse_flags
from dpdjax.config import PRESETS, HParams, TrainConfig, get_preset
from dpdjax.evaluation import EVALUATE_BUDGET, evaluate_run_dir
from dpdjax.signals import exit_status, interruptible, signal_name
from dpdjax.systems import SYSTEMS
from dpdjax.training_run import Stopped, train_run

PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
SystemName = Literal[SYSTEMS]  # type: ignore[valid-type]


@dataclasses.dataclass(frozen=True)
class Args:
    """Train the VDN/IB agents on the paper's passive-location task."""

    out: str
    """run directory (created; checkpoints, metrics, summary and plots go here)"""
    preset: PresetName = "paper"
    """training preset: """ + "; ".join(f"{p.name} ({p.description})" for p in PRESETS.values())
    seed: int = 0
    """PRNG seed of the run (0 <= seed < 2^32)"""
    resume: bool = False
    """continue from the latest checkpoint in --out"""
    no_comm: bool = False
    """naive agents: the central station sends no message (the paper's ablation)"""
    system: Optional[SystemName] = None
    """location system (default: the preset's, "dpd"): "dpd" (known waveform and transmit time),
    "dpd_unknown_t0" (unknown transmit time: TDOA-like DPD), "aoa" (bearings only)"""
    updates: Optional[int] = None
    """override the preset's number of updates (>= 1)"""
    progress: bool = True
    """show a progress bar"""
    devices: Optional[int] = None
    """split the episodes over this many devices with jax.sharding (default: all visible devices)"""
    distributed: bool = False
    """multi-host: call jax.distributed.initialize() first (run the same command on every host)"""


TRAIN_RANGES = {"seed": INT32_SEED, "updates": (1, None), "devices": (1, None)}


def resume_command(args: Args) -> str:
    """The command that continues the run of ``args``."""
    words = [sys.executable.rsplit("/", 1)[-1], "-m", "dpdjax.train", "--preset", args.preset, "--seed",
             str(args.seed), "--out", args.out, "--resume"]
    if args.no_comm:
        words.append("--no-comm")
    if args.system is not None:
        words += ["--system", args.system]
    if args.updates is not None:
        words += ["--updates", str(args.updates)]
    if args.devices is not None:
        words += ["--devices", str(args.devices)]
    return shlex.join(words)


def train_config(args: Args, config: TrainConfig | None = None) -> TrainConfig:
    """The TrainConfig the command trains: ``config`` (default: the preset's) with the flags
    ``--no-comm``, ``--system`` and ``--updates`` applied."""
    config = get_preset(args.preset).config if config is None else config
    config = dataclasses.replace(config, comm=not args.no_comm)
    if args.system is not None:
        config = dataclasses.replace(config, env=dataclasses.replace(config.env, system=args.system))
    if args.updates is not None:
        config = dataclasses.replace(config, n_updates=args.updates)
    return config


def run(args: Args, *, config: TrainConfig | None = None, hparams: HParams | None = None, guard=None) -> dict:
    """Train into ``args.out`` and return the summary (also written to DIR/summary.json).

    Args:
      args: the command line.
      config: a :class:`~dpdjax.config.TrainConfig` to train instead of the preset's
        (``args.preset`` is still recorded, and ``--no-comm`` / ``--updates`` still apply).
      hparams: the traced :class:`~dpdjax.config.HParams` (default: the preset's); recorded
        in DIR/config.json, so ``--resume`` and :func:`~dpdjax.runio.load_run` get them back.
      guard: the :class:`~dpdjax.signals.Guard` of an enclosing ``interruptible()`` block.
    """
    check_ranges(args, TRAIN_RANGES)
    if args.distributed:  # before anything touches a device
        jax.distributed.initialize()
    preset = get_preset(args.preset)
    config = train_config(args, config)
    return train_run(args.out, config, preset.hparams if hparams is None else hparams, preset=args.preset,
                     seed=args.seed, resume=args.resume, progress=args.progress, n_devices=args.devices, guard=guard)


def train_main(argv=None) -> int:
    """``python -m dpdjax.train``: returns the exit status."""
    args, status = parse_flags(Args, argv)
    if args is None:
        return status
    with interruptible() as guard, one_line_errors() as status:
        try:
            summary = run(args, guard=guard)
        except Stopped as s:
            where = (f"latest checkpoint {s.checkpoint}; resume with: {resume_command(args)}" if s.checkpoint else
                     "no checkpoint was written; start again with the same command")
            print(f"stopped by {signal_name(s.signum)} after update {s.update}: {where}", file=sys.stderr)
            return exit_status(s.signum)
        print(f"final bound {summary['final_bound_m']:.3f} m (random policy {summary['random_bound_m']:.3f} m, "
              f"initial {summary['initial_bound_m']:.3f} m) | {summary['env_steps']:,} env steps in "
              f"{summary['wall_time_s']:.0f} s | digest {summary['params_digest'][:12]}")
        print(f"wrote {os.path.join(args.out, 'summary.json')}, learning_curve.png, metrics.jsonl, checkpoints/")
        return 0
    return status.code


# ---------------------------------------------------------------------------------------
# EVALUATE
# ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate a trained run on its evaluation episodes (greedy policy and random policy)."""

    run: str
    """the training run directory (python -m dpdjax.train --out)"""
    out: str
    """output directory (created): evaluation.json and evaluation.png"""
    step: Optional[int] = None
    """the checkpoint (update count) to evaluate (default: the latest readable one; >= 1)"""
    episodes: Optional[int] = None
    """evaluation episodes (default: the run's eval_episodes; >= 1)"""
    map: Optional[str] = None
    """a map file (.json bumps or .npz noise grid, dpdjax.maps) to evaluate on (default: the run's held-out maps)"""
    baselines: bool = True
    """run the oracle and the baselines beside the policy (--no-baselines: faster; evaluation.json then has no oracle_bound_m / baselines)"""
    gradient_starts: Optional[int] = None
    """random starts of the gradient placements, the oracle on the true map and gradient on the empirical model (default 16; >= 1)"""
    gradient_steps: Optional[int] = None
    """projected Adam steps of each start of the gradient placements (default 200; >= 1)"""


EVALUATE_RANGES = {"step": (1, None), "episodes": (1, None), "gradient_starts": (1, None), "gradient_steps": (1, None)}


def evaluate_main(argv=None) -> int:
    """``dpdjax evaluate`` / ``python -m dpdjax.evaluate``: writes OUT/evaluation.json (fields
    final_bound_m, random_bound_m, initial_bound_m, ..., n_episodes; and, unless
    ``--no-baselines``, oracle_bound_m, ratio_to_oracle, baselines) and OUT/evaluation.png
    (map, trajectories, the oracle's geometry)."""
    args, status = parse_flags(EvaluateArgs, argv)
    if args is None:
        return status
    with interruptible(), one_line_errors() as status:
        check_ranges(args, EVALUATE_RANGES)
        budget = dataclasses.replace(EVALUATE_BUDGET, **{field: value for field, value in (
            ("n_starts", args.gradient_starts), ("steps", args.gradient_steps)) if value is not None})
        result = evaluate_run_dir(args.run, args.out, step=args.step, episodes=args.episodes, map_path=args.map,
                                  baselines=args.baselines, budget=budget)
        oracle = (f", oracle {result['oracle_bound_m']:.3f} m, ratio to the oracle {result['ratio_to_oracle']:.3f}"
                  if "oracle_bound_m" in result else "")
        print(f"final bound {result['final_bound_m']:.3f} m over {result['n_episodes']} episodes "
              f"(random policy {result['random_bound_m']:.3f} m{oracle}); "
              f"wrote {args.out}/evaluation.json, evaluation.png")
        return 0
    return status.code


COMMANDS = {"train": train_main, "baselines": baselines_main, "evaluate": evaluate_main}


def main(argv=None) -> int:
    """``dpdjax COMMAND [FLAGS]``; ``dpdjax COMMAND --help`` lists a command's flags."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in COMMANDS:
        got = f", got {argv[0]!r}" if argv and argv[0] not in ("-h", "--help") else ""
        print(f"usage: dpdjax {{{','.join(COMMANDS)}}} [FLAGS]{got}", file=sys.stderr if got else sys.stdout)
        return 2 if got or not argv else 0
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
