"""Shared pieces of the paper-figure experiments: presets, trained runs, evaluation, scoring.

Every experiment runs as ``python experiments/<name>.py --preset {quick,paper} --out DIR``:

* ``paper``: the paper's scenario (``dpdjax.train.PRESETS["paper"]``). Trained agents are the
  CLI run directories ``RUNS/paper_{comm,naive}_s{seed}`` (``python -m dpdjax.train --preset
  paper``); a missing one is trained with :func:`dpdjax.cli.run` (resumable checkpoints).
* ``quick``: a tiny configuration for tests. Both variants are trained for a few seeds, vmapped
  over seeds (one compile per variant), and cached under ``--cache`` so the experiments can
  share one training. XLA compiles at backend optimisation level 0 (compile time dominates
  at this size; the numbers are not for reporting).

Trained runs, whatever their source, are :class:`TrainedRun` records; the three variants are
``comm`` (with messages), ``naive`` (no message) and ``comm_noib`` (messages trained without
the information-bottleneck term, ``HParams(ib_lambda=0)``).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from dpdjax.baselines import (bound_of, circle_geometry, feasible_uniform, optimize_ga, optimize_geometry,
                              optimize_pso)
from dpdjax.cli import hparams_dict
from dpdjax.env import EnvConfig, EnvParams
from dpdjax.physics import World
from dpdjax.train import (PRESETS, HParams, TrainConfig, Trajectory, broadcast_world, evaluate,
                          forward_sequence, make_learner, make_train, preset_hparams)

ROOT = Path(__file__).resolve().parents[1]

# XLA options of the quick preset: backend optimisation level 0 halves compile time on CPU.
FAST_COMPILE = {"xla_backend_optimization_level": 0}

HELDOUT_MAP_SEED = 777  # World.random keys of the held-out maps (training uses the default map only)
STATIC_SEED = 31  # optimiser keys of the geometry baselines
RMSE_SEED = 28  # noise realisations of the eq. 28 Monte-Carlo RMSE


# ---------------------------------------------------------------------------------------
# PRESETS
# ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StaticBudget:
    """Budgets of the geometry baselines (``dpdjax.baselines``).

    Attributes:
      n_starts, steps: random starts and Adam steps of ``optimize_geometry``.
      population, generations: GA / PSO (evosax) sizes.
      n_random: random placements per world for the random baseline.
    """

    n_starts: int = 64
    steps: int = 400
    population: int = 128
    generations: int = 300
    n_random: int = 256


@dataclasses.dataclass(frozen=True)
class Preset:
    """What an experiment preset fixes.

    Attributes:
      name: "quick" or "paper".
      train: the training config of the agents.
      hparams: the HParams the agents train with (each variant overrides some, ``VARIANTS``).
      seeds: training seeds of each variant.
      fast_compile: compile with :data:`FAST_COMPILE` (quick only).
      static: budgets of the geometry baselines.
      n_static: optimiser keys of each baseline on the default map, and number of held-out
        maps (the same keys serve both, so one compile per method).
      starts_per_map: evaluation starts per held-out map (n_static * starts_per_map =
        train.eval_episodes, so held-out and default-map evaluations share a compile).
      episodes: greedy episodes of Fig. 6 (the first ones of the fixed evaluation starts).
      n_est: DPD realisations per step for the eq. 28 RMSE of Fig. 6.
    """

    name: str
    train: TrainConfig
    hparams: HParams
    seeds: Tuple[int, ...]
    fast_compile: bool
    static: StaticBudget
    n_static: int
    starts_per_map: int
    episodes: int
    n_est: int

    def __post_init__(self):
        if self.n_static * self.starts_per_map != self.train.eval_episodes:
            raise ValueError(f"n_static * starts_per_map must equal eval_episodes = {self.train.eval_episodes}")


QUICK_TRAIN = TrainConfig(env=EnvConfig(t_max=12), n_envs=16, n_updates=10, n_epochs=1, n_minibatches=1,
                          hidden=16, message_dim=2, chunk_updates=10, eval_episodes=16)

PRESET_TABLE: Dict[str, Preset] = {
    "quick": Preset(name="quick", train=QUICK_TRAIN, hparams=HParams(), seeds=(0, 1, 2), fast_compile=True,
                    static=StaticBudget(n_starts=8, steps=60, population=16, generations=20, n_random=64),
                    n_static=4, starts_per_map=4, episodes=2, n_est=100),
    "paper": Preset(name="paper", train=PRESETS["paper"], hparams=preset_hparams("paper"), seeds=(0, 1, 2, 3, 4),
                    fast_compile=False,
                    static=StaticBudget(), n_static=16, starts_per_map=16, episodes=4, n_est=200),
}

# variant -> (sends messages, HParams overrides on the preset's)
VARIANTS: Dict[str, Tuple[bool, Dict[str, float]]] = {
    "comm": (True, {}),
    "naive": (False, {}),
    "comm_noib": (True, {"ib_lambda": 0.0}),
}
VARIANT_LABELS = {"comm": "agents with messages", "naive": "naive agents",
                  "comm_noib": "agents with messages, no IB term"}


def parser(description: str, *, runs: bool = False, seeds: bool = False) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESET_TABLE), default="paper")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--cache", default=None,
                   help="cache of trained runs (default OUT/cache); experiments may share one")
    if runs:
        p.add_argument("--runs", default="runs", help="paper preset: directory of the CLI training runs")
    if seeds:
        p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default: the preset's)")
    return p


def setup(args) -> Tuple[Preset, Path, Path]:
    """(preset, out dir, cache dir) from parsed arguments; creates the directories."""
    preset = PRESET_TABLE[args.preset]
    out = Path(args.out)
    cache = Path(args.cache) if args.cache else out / "cache"
    out.mkdir(parents=True, exist_ok=True)
    cache.mkdir(parents=True, exist_ok=True)
    return preset, out, cache


# ---------------------------------------------------------------------------------------
# COMPILATION
# ---------------------------------------------------------------------------------------
_COMPILED: Dict[Any, Tuple[Any, float]] = {}


def timed(name: Any, fn: Callable, args: tuple, *, fast: bool):
    """Run ``fn(*args)`` compiled ahead of time; returns (outputs, compile_s, run_s).

    The executable is kept per (``name``, ``fast``, argument shapes), so a second call with
    equal shapes does not recompile and ``compile_s`` is 0. ``name`` must identify ``fn``
    including what it closes over (e.g. a config).
    """
    args = jax.tree.map(jnp.asarray, args)
    spec = (name, fast, jax.tree.structure(args),
            tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(args)))
    compile_s = 0.0
    if spec not in _COMPILED:
        t0 = time.perf_counter()
        exe = jax.jit(fn, compiler_options=FAST_COMPILE if fast else None).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        _COMPILED[spec] = (exe, compile_s)
    exe, _ = _COMPILED[spec]
    t0 = time.perf_counter()
    out = jax.block_until_ready(exe(*args))
    return out, compile_s, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------
# TRAINED RUNS
# ---------------------------------------------------------------------------------------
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
      summary: the CLI's summary.json, when there is one.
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


def config_json(config) -> dict:
    """A dataclass config as JSON-ready nested dicts."""
    return jsonable(dataclasses.asdict(config))


def jsonable(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def variant_hparams(preset: Preset, variant: str) -> HParams:
    """The HParams of a variant: the preset's, with the variant's overrides."""
    return preset.hparams.replace(**VARIANTS[variant][1])




def save_json(path: Path, obj) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(jsonable(obj), indent=2))
    os.replace(tmp, path)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(jsonable(obj), sort_keys=True).encode()).hexdigest()[:12]


def _quick_cache_dir(preset: Preset, cache: Path) -> Path:
    key = dict(train=config_json(preset.train), seeds=preset.seeds,
               variants={v: hparams_dict(variant_hparams(preset, v)) for v in VARIANTS})
    return cache / f"quick-{_digest(key)}"


def quick_runs(preset: Preset, cache: Path) -> Dict[str, List[TrainedRun]]:
    """The quick preset's trained runs, cached: comm and naive for every seed, comm_noib for
    the first seed. Trains what is missing: comm and comm_noib in one call vmapped over
    (seed, hparams), naive in another."""
    from flax import serialization
    d = _quick_cache_dir(preset, cache)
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
                params = jax.device_get(jax.tree.map(lambda x: x[i], runner.params))
                (d / f"{v}_s{s}.msgpack").write_bytes(serialization.msgpack_serialize(params))
                np.savez(d / f"{v}_s{s}_metrics.npz", **{k: np.asarray(m[i]) for k, m in metrics.items()})
            walls[str(comm)] = dict(compile_s=c_s, run_s=r_s)
        save_json(done, dict(train=config_json(preset.train), seeds=preset.seeds, walls=walls))
    walls = json.loads(done.read_text())["walls"]
    out = {}
    for v, seeds in wanted.items():
        comm, hp = VARIANTS[v][0], variant_hparams(preset, v)
        config = dataclasses.replace(preset.train, comm=comm)
        out[v] = []
        for s in seeds:
            params = serialization.msgpack_restore((d / f"{v}_s{s}.msgpack").read_bytes())
            with np.load(d / f"{v}_s{s}_metrics.npz") as z:
                metrics = {k: z[k] for k in z.files}
            w = walls[str(comm)]
            out[v].append(TrainedRun(variant=v, seed=s, config=config, hparams=hp, params=params,
                                     metrics=metrics, train_wall_s=w["compile_s"] + w["run_s"],
                                     source=str(d / f"{v}_s{s}.msgpack")))
    return out


def _metrics_from_rows(rows) -> Dict[str, np.ndarray]:
    keys = [k for k, v in rows[0].items() if isinstance(v, list)]
    return {k: np.concatenate([np.asarray(r[k], np.float64) for r in rows]) for k in keys}


def load_trained(directory: Path, variant: str, hparams: Optional[HParams] = None) -> TrainedRun:
    """A training run directory (``python -m dpdjax.train`` or :func:`train_run_dir`);
    ``hparams`` default: those recorded in its config.json."""
    from dpdjax.cli import load_run
    config, runner, meta = load_run(str(directory))
    rows = meta["metrics"]
    summary_path = Path(directory) / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    wall = summary["wall_time_s"] if summary and "wall_time_s" in summary else sum(r["wall_s"] for r in rows)
    return TrainedRun(variant=variant, seed=int(meta["seed"]), config=config,
                      hparams=meta["hparams"] if hparams is None else hparams,
                      params=runner.params, metrics=_metrics_from_rows(rows), train_wall_s=float(wall),
                      source=str(directory), summary=summary)


def _guard_in_progress(directory: Path, quiet_minutes: float = 15.0) -> None:
    """Refuse to touch a run another process is still writing (no summary, recent files)."""
    newest = max((p.stat().st_mtime for p in directory.rglob("*")), default=0.0)
    if time.time() - newest < quiet_minutes * 60:
        raise RuntimeError(f"{directory} has no summary.json but was written {time.time() - newest:.0f} s ago: "
                           "a training run seems to be in progress; wait for it or choose other --seeds")


def cli_run(runs: Path, variant: str, seed: int) -> TrainedRun:
    """RUNS/paper_{comm,naive}_s{seed}: the CLI's paper preset (:func:`train_run_dir`), trained
    or resumed if it has no summary.json; a finished run of another config is refused."""
    comm, _ = VARIANTS[variant]
    directory = Path(runs) / f"paper_{variant}_s{seed}"
    if not (directory / "summary.json").exists():
        print(f"training {directory} (~10 min on 2 cores; resumable)", flush=True)
    train_run_dir(directory, dataclasses.replace(PRESETS["paper"], comm=comm), preset_hparams("paper"), seed,
                  preset="paper")
    return load_trained(directory, variant)


def train_run_dir(directory: Path, config: TrainConfig, hparams: HParams, seed: int, *, preset: str) -> None:
    """Train a config with given HParams into a run directory with the CLI's own loop
    (:func:`dpdjax.cli.run`: orbax checkpoints per chunk, metrics.jsonl, summary.json);
    resumes from the latest checkpoint, refuses a directory another process is writing, and
    does nothing if summary.json exists (a finished run of another config or HParams is refused)."""
    from dpdjax.cli import Args, config_dict, run
    directory = Path(directory)
    args = Args(out=str(directory), preset=preset, seed=seed, no_comm=not config.comm, progress=False)
    if (directory / "summary.json").exists():
        saved = json.loads((directory / "config.json").read_text())
        if saved != config_dict(config, args, hparams):
            raise RuntimeError(f"{directory} holds a finished run of another config or HParams; "
                               "move it away or use another --runs / --cache")
        return
    resume = (directory / "checkpoints").is_dir() and any((directory / "checkpoints").iterdir())
    if directory.exists():
        _guard_in_progress(directory)
    run(dataclasses.replace(args, resume=resume), config=config, hparams=hparams)


def trained_runs(preset: Preset, variant: str, seeds: Sequence[int], *, runs: Path, cache: Path) -> List[TrainedRun]:
    """The runs of one variant for the given seeds (quick: the cache; paper: run directories,
    with comm_noib trained under ``cache``)."""
    if preset.name == "quick":
        have = {r.seed: r for r in quick_runs(preset, cache)[variant]}
        missing = [s for s in seeds if s not in have]
        if missing:
            raise ValueError(f"quick preset has {variant} seeds {sorted(have)}, not {missing}")
        return [have[s] for s in seeds]
    if variant == "comm_noib":
        out = []
        for s in seeds:
            d = cache / f"paper_comm_noib_s{s}"
            if not (d / "summary.json").exists():
                print(f"training {d} (HParams(ib_lambda=0); ~10 min on 2 cores; resumable)", flush=True)
            train_run_dir(d, dataclasses.replace(preset.train, comm=True), variant_hparams(preset, variant), s,
                          preset="paper")
            out.append(load_trained(d, variant))
        return out
    return [cli_run(runs, variant, s) for s in seeds]


def final_mean(x: np.ndarray, fraction: float = 0.1) -> float:
    """Mean over the last ``fraction`` of a per-update series (at least one update)."""
    n = max(1, int(round(len(x) * fraction)))
    return float(np.mean(np.asarray(x)[-n:]))


# ---------------------------------------------------------------------------------------
# EVALUATION
# ---------------------------------------------------------------------------------------
def default_worlds(n: int) -> World:
    """The default map with a leading axis of size n."""
    return broadcast_world(World.default(), n).world


def heldout_worlds(n: int) -> World:
    """n held-out random maps (``World.random``, keys fold_in(HELDOUT_MAP_SEED, i)), [n] batched."""
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(HELDOUT_MAP_SEED), i) for i in range(n)])
    return jax.vmap(lambda k: World.random(k))(keys)


def repeat_worlds(worlds: World, k: int) -> World:
    """Each world repeated k times (map-major): [n] -> [n k]."""
    return jax.tree.map(lambda x: jnp.repeat(x, k, axis=0), worlds)


def evaluate_run(preset: Preset, run: TrainedRun, worlds: World, key=None):
    """Greedy and random-policy episodes of ``run`` on per-episode ``worlds`` ([N] batched).

    ``key`` defaults to ``PRNGKey(eval_seed)`` (the CLI's fixed evaluation starts). Returns
    (greedy Trajectory, random Trajectory, compile_s, run_s).
    """
    n = jax.tree.leaves(worlds)[0].shape[0]
    config = dataclasses.replace(run.config, eval_episodes=n)
    key = jax.random.PRNGKey(config.eval_seed) if key is None else key
    fn = lambda params, env_params, k: evaluate(config, params, env_params, k)
    (greedy, rand), c_s, r_s = timed(("evaluate", config), fn, (run.params, EnvParams(world=worlds), key),
                                     fast=preset.fast_compile)
    return greedy, rand, c_s, r_s


def agent_values(preset: Preset, run: TrainedRun, traj: Trajectory) -> np.ndarray:
    """V_i = sum_a pi_i(a) Q_i(a) along a trajectory (forward_sequence).  -> [T, N, L]."""
    learner = make_learner(run.config)

    def fn(params, traj):
        logits, q, _, _ = forward_sequence(learner, params, traj)
        return jnp.sum(jax.nn.softmax(logits) * q, -1)

    v, _, _ = timed(("values", run.config), fn, (run.params, traj), fast=preset.fast_compile)
    return np.asarray(v)


# ---------------------------------------------------------------------------------------
# GEOMETRY BASELINES
# ---------------------------------------------------------------------------------------
STATIC_METHODS = ("gradient (true world, oracle)", "gradient (empirical)", "GA (empirical)", "PSO (empirical)",
                  "circle rule", "random placement")


class StaticResult(NamedTuple):
    """One baseline over a batch of B worlds.

    stations: [B, L, 2] m (random placement: [B, S, L, 2], S samples per world);
    bound_true, bound_empirical: [B] m ([B, S]); in_low_snr: [B, L] bool ([B, S, L]);
    compile_s, run_s: wall times of the whole batch.
    """

    stations: np.ndarray
    bound_true: np.ndarray
    bound_empirical: np.ndarray
    in_low_snr: np.ndarray
    compile_s: float
    run_s: float


def static_geometries(preset: Preset, worlds: World, methods: Sequence[str] = STATIC_METHODS
                      ) -> Dict[str, StaticResult]:
    """Run the geometry baselines on each of B worlds ([B] batched), keys
    fold_in(STATIC_SEED, b); the circle rule's ring phase is 2 pi b / (B L) (its orientation
    spread over the L-fold symmetric range). Scored on each true world and its empirical model."""
    L, b = preset.train.env.n_stations, preset.static
    B = jax.tree.leaves(worlds)[0].shape[0]
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(STATIC_SEED), i) for i in range(B)])
    phases = 2 * jnp.pi * jnp.arange(B) / (B * L)
    fns = {
        "gradient (true world, oracle)": lambda w, k, ph: optimize_geometry(
            w, k, n_stations=L, n_starts=b.n_starts, steps=b.steps).stations,
        "gradient (empirical)": lambda w, k, ph: optimize_geometry(
            w.empirical(), k, n_stations=L, n_starts=b.n_starts, steps=b.steps).stations,
        "GA (empirical)": lambda w, k, ph: optimize_ga(
            w.empirical(), k, n_stations=L, population=b.population, generations=b.generations).stations,
        "PSO (empirical)": lambda w, k, ph: optimize_pso(
            w.empirical(), k, n_stations=L, population=b.population, generations=b.generations).stations,
        "circle rule": lambda w, k, ph: circle_geometry(w, n_stations=L, phase=ph).stations,
        "random placement": lambda w, k, ph: feasible_uniform(k, w, (b.n_random, L)),
    }
    out = {}
    for name in methods:
        def score(w, k, ph, fn=fns[name]):
            st = fn(w, k, ph)
            return st, bound_of(w, st), bound_of(w.empirical(), st), w.in_low_snr(st)
        (st, bt, be, low), c_s, r_s = timed(("static", name, L, b), jax.vmap(score), (worlds, keys, phases),
                                            fast=preset.fast_compile)
        out[name] = StaticResult(*map(np.asarray, (st, bt, be, low)), compile_s=c_s, run_s=r_s)
    return out


# ---------------------------------------------------------------------------------------
# STATISTICS AND PLOTS
# ---------------------------------------------------------------------------------------
def mean_std(x, ddof: int = 0) -> dict:
    x = np.asarray(x, np.float64).ravel()
    return dict(mean=float(x.mean()), std=float(x.std(ddof=ddof)) if x.size > ddof else 0.0, n=int(x.size),
                min=float(x.min()), max=float(x.max()))


def plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot
    return pyplot


def meta(preset: Preset, **extra) -> dict:
    """Provenance stored with every result: preset, configs, seeds, versions."""
    return dict(preset=preset.name, train_config=config_json(preset.train), static_budget=config_json(preset.static),
                seeds=list(preset.seeds), heldout_map_seed=HELDOUT_MAP_SEED, static_seed=STATIC_SEED,
                fast_compile=preset.fast_compile, jax=jax.__version__, device=str(jax.devices()[0]), **extra)
