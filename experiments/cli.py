"""The experiments' shared command line (``--preset``, ``--out``, ``--cache``, ``--runs``,
``--seeds`` / ``--seed``), their output directories, and the provenance stored with every result."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import jax

from dpdjax.baselines.suite import SUITE_SEED
from dpdjax.cliutil import INT32_SEED, OneLineParser, ranged
from dpdjax.config import config_to_dict
from dpdjax.evaluation import HELDOUT_MAP_SEED
from dpdjax.runio import atomic_write_json, atomic_write_text, jsonable
from experiments.presets import EXPERIMENT_PRESETS, ExperimentPreset
from experiments.runs import TrainedRun, trained_runs


class Setup(NamedTuple):
    """What an experiment's command line fixes: the parsed arguments, the preset, the output and
    cache directories (created), and the training seeds (``--seeds``, ``--seed`` or the preset's)."""

    args: argparse.Namespace
    preset: ExperimentPreset
    out: Path
    cache: Path
    seeds: Tuple[int, ...]

    def trained(self, variant: str, seeds: Optional[Sequence[int]] = None) -> List[TrainedRun]:
        """The trained runs of ``variant`` for ``seeds`` (default: all of :attr:`seeds`)."""
        return trained_runs(self.preset, variant, self.seeds if seeds is None else seeds,
                            runs=Path(self.args.runs), cache=self.cache)


def parse(description: str, argv=None, *, seeds: bool = False, seed: Optional[str] = None,
          extra: Optional[Callable[[argparse.ArgumentParser], object]] = None,
          presets: Optional[Dict[str, ExperimentPreset]] = None, compare: Optional[str] = None) -> Setup:
    """Parse an experiment's command line: ``--preset``, ``--out``, ``--cache``, ``--runs``, and
    ``--seeds`` (``seeds``) and / or ``--seed`` (``seed``: its help text), ``--compare RUN_DIR ...``
    (``compare``: its help text; ``args.compare``, default empty), plus what ``extra(parser)``
    adds; create the directories. ``presets``: the experiment presets ``--preset`` names
    (default :data:`~experiments.presets.EXPERIMENT_PRESETS`).
    :attr:`Setup.seeds` is ``--seeds`` (or the preset's) where there is ``--seeds``, else
    ``(--seed,)``."""
    p = OneLineParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    presets = EXPERIMENT_PRESETS if presets is None else presets
    p.add_argument("--preset", choices=sorted(presets), default="paper")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--cache", default=None,
                   help="cache of trained runs (default OUT/cache); experiments may share one")
    p.add_argument("--runs", default="runs", help="paper preset: directory of the CLI training runs")
    if seeds:
        p.add_argument("--seeds", type=ranged(int, *INT32_SEED), nargs="+", default=None, help="training seeds (default: the preset's)")
    if seed is not None:
        p.add_argument("--seed", type=ranged(int, *INT32_SEED), default=0, help=seed)
    if compare is not None:
        p.add_argument("--compare", nargs="+", default=[], metavar="RUN_DIR", help=compare)
    if extra is not None:
        extra(p)
    args = p.parse_args(argv)
    preset = presets[args.preset]
    out = Path(args.out)
    cache = Path(args.cache) if args.cache else out / "cache"
    out.mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)
    if seeds:
        chosen = tuple(args.seeds) if args.seeds else preset.seeds
    else:
        chosen = (args.seed,) if seed is not None else preset.seeds
    return Setup(args=args, preset=preset, out=out, cache=cache, seeds=chosen)


def meta(preset: ExperimentPreset, **extra) -> dict:
    """Provenance stored with every result: preset, configs, seeds, versions."""
    return dict(preset=preset.name, training_preset=preset.training, train_config=config_to_dict(preset.train),
                static_budget=jsonable(preset.static), seeds=list(preset.seeds), heldout_map_seed=HELDOUT_MAP_SEED,
                static_seed=SUITE_SEED, fast_compile=preset.fast_compile, jax=jax.__version__,
                device=str(jax.devices()[0]), **extra)


def write_results(out: Path, name: str, result: dict, md: str, wall_s: float) -> dict:
    """Write OUT/NAME.md and OUT/NAME.json (atomically), print the table and what was written
    (the figure OUT/NAME.png is the caller's), and return ``result``."""
    atomic_write_text(out / f"{name}.md", md)
    atomic_write_json(out / f"{name}.json", result)
    print(md)
    print(f"wrote {out / (name + '.json')}, {name}.md and {name}.png ({wall_s:.1f} s)")
    return result
