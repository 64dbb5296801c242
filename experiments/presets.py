"""Experiment presets: which training preset the agents use and how large the evaluations are.

* ``paper``: the paper's scenario, training preset ``dpdjax.config.PRESETS["paper"]``. Trained
  agents are the run directories ``RUNS/paper_{comm,naive}_s{seed}`` (``python -m dpdjax.train
  --preset paper``); a missing one is trained (resumable checkpoints).
* ``quick``: training preset ``PRESETS["quick"]``, a tiny configuration for tests. Both variants
  are trained for a few seeds, vmapped over seeds (one compile per variant), and cached so the
  experiments can share one training. XLA compiles at backend optimisation level 0
  (:data:`dpdjax.timing.FAST_COMPILE`: compile time dominates at this size; the numbers are
  not for reporting).
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

from dpdjax.baselines.suite import SuiteBudget
from dpdjax.config import PRESETS, HParams, TrainConfig


@dataclasses.dataclass(frozen=True)
class ExperimentPreset:
    """What an experiment preset fixes.

    Attributes:
      name: "quick" or "paper".
      training: the name of the training preset in :data:`dpdjax.config.PRESETS` (its config
        and HParams; each variant overrides some HParams, :data:`experiments.runs.VARIANTS`).
      seeds: training seeds of each variant.
      fast_compile: compile with :data:`dpdjax.timing.FAST_COMPILE` (quick only).
      static: budgets of the geometry baselines.
      n_static: optimiser keys of each baseline on the default map, and number of held-out
        maps (the same keys serve both, so one compile per method).
      starts_per_map: evaluation starts per held-out map (n_static * starts_per_map =
        train.eval_episodes, so held-out and default-map evaluations share a compile).
      episodes: greedy episodes of Fig. 6 (the first ones of the fixed evaluation starts).
      n_est: DPD realisations per step for the eq. 28 RMSE of Fig. 6.
      claim_ii_episodes: greedy episodes per seed of claim (ii) (every seed of the agents with
        messages, every step; the first ones of the fixed evaluation starts).
      claim_ii_n_est: DPD realisations per step and episode of claim (ii).
    """

    name: str
    training: str
    seeds: Tuple[int, ...]
    fast_compile: bool
    static: SuiteBudget
    n_static: int
    starts_per_map: int
    episodes: int
    n_est: int
    claim_ii_episodes: int
    claim_ii_n_est: int

    def __post_init__(self):
        if self.training not in PRESETS:
            raise ValueError(f"training: must be one of {sorted(PRESETS)}, got {self.training!r}")
        if not 1 <= self.claim_ii_episodes <= self.train.eval_episodes:
            raise ValueError(f"claim_ii_episodes: must be in [1, eval_episodes = {self.train.eval_episodes}], "
                             f"got {self.claim_ii_episodes}")
        if self.n_static * self.starts_per_map != self.train.eval_episodes:
            raise ValueError(f"n_static * starts_per_map must equal eval_episodes = {self.train.eval_episodes}")

    @property
    def train(self) -> TrainConfig:
        """The training config of the agents (the training preset's)."""
        return PRESETS[self.training].config

    @property
    def hparams(self) -> HParams:
        """The HParams the agents train with (the training preset's)."""
        return PRESETS[self.training].hparams


EXPERIMENT_PRESETS: Dict[str, ExperimentPreset] = {p.name: p for p in (
    ExperimentPreset(name="quick", training="quick", seeds=(0, 1, 2), fast_compile=True,
                     static=SuiteBudget(n_starts=8, steps=60, population=16, generations=20, n_random=64),
                     n_static=4, starts_per_map=4, episodes=2, n_est=100,
                     claim_ii_episodes=4, claim_ii_n_est=8),
    ExperimentPreset(name="paper", training="paper", seeds=(0, 1, 2, 3, 4), fast_compile=False,
                     static=SuiteBudget(), n_static=16, starts_per_map=16, episodes=4, n_est=200,
                     claim_ii_episodes=64, claim_ii_n_est=16),
)}
