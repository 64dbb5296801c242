"""Training configuration: the static :class:`TrainConfig`, the traced :class:`HParams`, and the
one registry of named presets (:data:`PRESETS`), each carrying both.

A preset is what ``python -m dpdjax.train --preset NAME`` trains; experiments and benchmarks
name presets from this registry too. ``config_to_dict`` / ``config_from_dict`` give the JSON
form stored in a run directory's ``config.json``.
"""

from __future__ import annotations

import dataclasses
from typing import Dict

from flax import struct

from dpdjax.env import EnvConfig


@struct.dataclass
class HParams:
    """Traced hyperparameters: sweep or vmap them without recompiling.

    Attributes:
      lr: Adam learning rate.
      gamma: discount (eq. 16).
      td_lambda: lambda of the TD(lambda) targets.
      ent_coef: entropy bonus weight.
      clip_eps: policy ratio clip.
      vf_coef: weight of L_TD + lambda L_IB against the actor loss.
      ib_lambda: lambda of eq. 23.
      ib_beta: beta of eq. 22 (compression weight).
      prior_std: s, the std of the message prior N(0, s^2).
      max_grad_norm: global gradient-norm clip.
    """

    lr: float = 1e-3
    gamma: float = 0.95
    td_lambda: float = 0.8
    ent_coef: float = 0.01
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ib_lambda: float = 0.1
    ib_beta: float = 0.01
    prior_std: float = 1.0
    max_grad_norm: float = 1.0


ADVANTAGES = ("eq25", "eq25_lambda", "gae")
SHAPINGS = ("exact", "terminal_bonus", "none")
DECODER_INPUTS = ("observation", "history")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training structure (shapes, loop lengths). Hashable.

    Attributes:
      env: the environment's static config (stations, t_max, actions).
      n_envs: parallel episodes per update (>= 1).
      n_updates: updates in total.
      n_epochs, n_minibatches: gradient passes over each rollout (minibatches split envs).
      hidden: GRU / MLP width.
      message_dim: d, the message size (real numbers) before the bottleneck.
      comm: send the central station's message (False: the paper's naive agents).
      chunk_updates: updates per jitted chunk (one checkpoint per chunk).
      eval_episodes: evaluation starts for the summary (fixed key ``eval_seed``).
      eval_seed: key of the evaluation starts and noise.
      random_worlds: draw a random map per environment each update (``World.random``);
        evaluation then runs on held-out random maps (:func:`dpdjax.evaluation.heldout_worlds`).
      random_emitter: with ``random_worlds``, the emitter is uniform in the central half of
        each map (only the central station's DPD estimate reveals it).
      n_regions: low-SNR bumps per random map.
      ring_regions: of those, how many are centred on the ring of best free-space positions
        (``World.random``'s ``ring_regions``: they cut it, as the default map's clusters do).
      advantage: "eq25", the paper's A_i = Q_i(a_i) - E_pi Q_i; "eq25_lambda" (default), eq. 25
        plus the TD(lambda) correction (return - Q_tot); or "gae", the TD(lambda) return minus
        E_pi Q_tot, shared by all stations.
      shaping: the rewards the learner optimises (:func:`dpdjax.train.learning_rewards`):
        "exact" (default), potential-based shaping with Phi(terminal) = 0, which leaves the
        ranking of policies by the environment's return unchanged; "terminal_bonus", the former
        variant that keeps gamma Phi(s_T) at the end of an episode (a bonus on the final bound);
        "none", the environment's reward.
      vice_ids: give every station a one-hot station id (the shared networks can then learn a
        fixed role per vice station). False: vice stations are interchangeable (identical
        input but for their own observations and the message; only the central station is
        marked), so one vice policy serves any number of vice stations, and vice stations can
        tell their roles apart only from their own observations or the central station's message.
      dueling: the critic's head is V + A - mean A (Wang et al. 2016); False: plain Q outputs
        (the paper's critic).
      decoder_input: what the IB decoder q(a^v | m_c, .) sees of a vice station: "observation"
        (its current observation o^v, the default) or "history" (its actor's GRU state, a
        summary of the history rho^v, as eq. 22 writes it).
      rule_prior: the actor's initial logit of the rule action (``env.rule_action``; 0: none):
        the last layer's bias starts at this value for that action and 0 for the moves, so the
        initial policy takes the rule's move with probability e^b / (e^b + n_moves) and the
        initial greedy policy is the sense-and-search rule; learning moves the bias like any
        other parameter.
      rule_imitation: weight c of a cross-entropy toward the rule action added to the actor's
        loss (``env.rule_action``; 0: none): c * mean over steps, episodes and stations of
        -log pi(rule | o). It is the KL divergence from the deterministic rule policy to pi,
        a regulariser that keeps the policy on the rule wherever the advantages do not pay
        for leaving it (docs/design.md section 6).
      param_average: decay rho of an exponential moving average of the parameters, updated
        after every update, avg <- rho avg + (1 - rho) params (Polyak averaging; 0: none, the
        default). The average is the policy that evaluations and the summary use
        (``RunnerState.policy``); training, its rollouts and the optimiser use the parameters
        themselves. An average over ~1 / (1 - rho) updates damps the update-to-update noise of
        the final policy.
      lr_decay_start: fraction of ``n_updates`` after which the learning rate decays: the
        update with 0-based index u uses ``HParams.lr`` times min(1, (n_updates - u) /
        (n_updates - lr_decay_start * n_updates)), constant up to that point and then linear
        towards 0 at the end of training (1.0: constant throughout, the default). The updates
        before the decay are bit for bit those of the constant rate, so a run's early learning
        (its time to quality) is unchanged and only its last stretch anneals.
      ent_decay_start: the same schedule for the entropy bonus: the update with 0-based index
        u uses ``HParams.ent_coef`` times min(1, (n_updates - u) / (n_updates -
        ent_decay_start * n_updates)), so the policy sharpens over the last stretch of training
        once its exploration has done its work (1.0: constant throughout, the default).
      critic_truth: the critic also reads truth features of each state (the bound's gradient
        in each station's position, the bound, the true noise rise and its gradient, the
        true emitter: :mod:`dpdjax.privileged`), an asymmetric actor-critic. Training only:
        the actor, the encoder and every evaluation see the observations alone, and the
        critic is not deployed (False: the critic sees what the actors see, the default).
      pipeline: each update learns from the rollout that the update before it collected, while
        its own rollout, with the parameters it starts from, waits for the next update (a
        policy lag of one update; the first update learns from a rollout collected at
        initialisation). The rollout and the learning of an update then depend on nothing of
        each other, so they run at the same time on two devices (:mod:`dpdjax.stages`; on one
        device one after the other: the same algorithm). False: each update learns from its
        own rollout (the default).
    """

    env: EnvConfig = EnvConfig()
    n_envs: int = 256
    n_updates: int = 200
    n_epochs: int = 2
    n_minibatches: int = 4
    hidden: int = 64
    message_dim: int = 8
    comm: bool = True
    chunk_updates: int = 20
    eval_episodes: int = 256
    eval_seed: int = 12345
    random_worlds: bool = False
    random_emitter: bool = False
    n_regions: int = 8
    ring_regions: int = 0
    advantage: str = "eq25_lambda"
    shaping: str = "exact"
    vice_ids: bool = True
    dueling: bool = True
    decoder_input: str = "observation"
    rule_prior: float = 0.0
    rule_imitation: float = 0.0
    param_average: float = 0.0
    lr_decay_start: float = 1.0
    ent_decay_start: float = 1.0
    critic_truth: bool = False
    pipeline: bool = False

    def __post_init__(self):
        def bad(field, msg):
            raise ValueError(f"{field}: {msg}")
        for name in ("n_envs", "n_updates", "n_epochs", "n_minibatches", "hidden", "message_dim",
                     "chunk_updates", "eval_episodes", "n_regions"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                bad(name, f"must be an integer >= 1, got {v!r}")
        if not (isinstance(self.eval_seed, int) and 0 <= self.eval_seed < 2 ** 32):
            bad("eval_seed", f"must be an integer in [0, 2^32), got {self.eval_seed!r}")
        for name in ("comm", "random_worlds", "random_emitter", "vice_ids", "dueling", "critic_truth", "pipeline"):
            if not isinstance(getattr(self, name), bool):
                bad(name, f"must be True or False, got {getattr(self, name)!r}")
        if self.n_envs % self.n_minibatches:
            bad("n_minibatches", f"must divide n_envs = {self.n_envs}, got {self.n_minibatches}")
        if self.advantage not in ADVANTAGES:
            bad("advantage", f"must be one of {ADVANTAGES}, got {self.advantage!r}")
        if self.decoder_input not in DECODER_INPUTS:
            bad("decoder_input", f"must be one of {DECODER_INPUTS}, got {self.decoder_input!r}")
        if self.shaping not in SHAPINGS:
            bad("shaping", f"must be one of {SHAPINGS}, got {self.shaping!r}")
        if self.random_emitter and not self.random_worlds:
            bad("random_emitter", "needs random_worlds=True")
        if not (isinstance(self.ring_regions, int) and not isinstance(self.ring_regions, bool)
                and 0 <= self.ring_regions <= self.n_regions):
            bad("ring_regions", f"must be an integer in [0, n_regions = {self.n_regions}], got {self.ring_regions!r}")
        if self.ring_regions and not self.random_worlds:
            bad("ring_regions", "needs random_worlds=True")
        if not isinstance(self.env, EnvConfig):
            bad("env", f"must be an EnvConfig, got {type(self.env).__name__}")
        if not (isinstance(self.rule_prior, (int, float)) and not isinstance(self.rule_prior, bool)
                and 0.0 <= self.rule_prior <= 20.0):
            bad("rule_prior", f"must be a number in [0, 20], got {self.rule_prior!r}")
        if self.rule_prior and not self.env.rule_action:
            bad("rule_prior", "needs env.rule_action=True")
        if not (isinstance(self.rule_imitation, (int, float)) and not isinstance(self.rule_imitation, bool)
                and 0.0 <= self.rule_imitation <= 100.0):
            bad("rule_imitation", f"must be a number in [0, 100], got {self.rule_imitation!r}")
        if self.rule_imitation and not self.env.rule_action:
            bad("rule_imitation", "needs env.rule_action=True")
        if not (isinstance(self.param_average, (int, float)) and not isinstance(self.param_average, bool)
                and 0.0 <= self.param_average < 1.0):
            bad("param_average", f"must be a number in [0, 1), got {self.param_average!r}")
        for name in ("lr_decay_start", "ent_decay_start"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= 1.0):
                bad(name, f"must be a number in [0, 1], got {v!r}")
        if self.random_worlds and self.env.n_emitters > 1:
            bad("random_worlds", f"draws maps with one emitter, got env.n_emitters = {self.env.n_emitters}")

    @property
    def env_steps_per_update(self) -> int:
        return self.n_envs * self.env.t_max

    @property
    def map_kwargs(self) -> dict:
        """The map distribution of ``random_worlds``: ``World.random``'s keyword arguments."""
        return dict(n_regions=self.n_regions, random_emitter=self.random_emitter, ring_regions=self.ring_regions)


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named training setup: what to train and with which traced hyperparameters.

    Attributes:
      name: the registry key (``--preset NAME``).
      config: the static :class:`TrainConfig`.
      hparams: the :class:`HParams` it trains with.
      description: one line for ``--help`` and the README.
    """

    name: str
    config: TrainConfig
    hparams: HParams = HParams()
    description: str = ""


def _paper_config() -> TrainConfig:
    # The paper's scenario: 3 stations, t_max 100, the default world. Interchangeable vice
    # stations (no station ids): which of the ring's three gaps a vice station should take
    # depends on where the others are, which only the central station sees, so that is what a
    # message can carry. A 2000 m move lets a station hop across the forbidden disc to another
    # gap in one step (receivers are off while moving) instead of crawling through the
    # low-SNR clusters between gaps.
    return TrainConfig(env=EnvConfig(n_stations=3, t_max=100, distances=(100.0, 300.0, 800.0, 2000.0)),
                       n_envs=128, n_updates=300, n_epochs=2, n_minibatches=2, hidden=64, message_dim=8,
                       chunk_updates=25, eval_episodes=256, vice_ids=False)


# The paper presets keep more entropy: with ent_coef 0.01 the stations commit early to two
# sharing one gap of the ring.
_PAPER_HPARAMS = HParams(ent_coef=0.03)

PRESETS: Dict[str, Preset] = {p.name: p for p in (
    Preset("smoke", TrainConfig(env=EnvConfig(t_max=30), n_envs=64, n_updates=60, n_epochs=2, n_minibatches=2,
                                hidden=32, message_dim=4, chunk_updates=15, eval_episodes=256),
           description="a minute on 2 cores, compile included"),
    Preset("test", TrainConfig(env=EnvConfig(t_max=8), n_envs=16, n_updates=6, n_epochs=1, n_minibatches=2,
                               hidden=16, message_dim=2, chunk_updates=2, eval_episodes=32),
           description="seconds: for tests of checkpointing and resume"),
    Preset("quick", TrainConfig(env=EnvConfig(t_max=12), n_envs=16, n_updates=10, n_epochs=1, n_minibatches=1,
                                hidden=16, message_dim=2, chunk_updates=10, eval_episodes=16),
           description="the experiments' quick preset: a tiny configuration for tests"),
    Preset("paper", _paper_config(), _PAPER_HPARAMS,
           description="the paper's scenario, ~11 minutes on 2 cores"),
    # The paper's scenario on a distribution of maps: a random emitter position and random
    # low-SNR regions per episode, evaluated on held-out maps. Vice stations learn where the
    # emitter is only from their own signals or the central station's message.
    Preset("paper_random", dataclasses.replace(_paper_config(), random_worlds=True, random_emitter=True),
           _PAPER_HPARAMS, description="the paper's scenario on random maps with a random emitter"),
)}

# The paper's scenario trained for time to quality (benchmarks/time_to_quality.py): the
# environment's fast kernels (the same model to rounding), GRU / MLP width 32 instead of 64,
# one epoch in four minibatches of 32 episodes instead of two epochs in two, three times the
# learning rate, and 400 updates. The networks' arithmetic per environment step is roughly a
# fifth of paper's (estimated from the layer sizes; on a CPU the forward and backward passes are
# bound by their GEMMs' arithmetic), and an update takes 0.4x the time (0.64 against 1.62 s
# measured interleaved on the 2-core VM; the environment is then ~42% of it). The learning rate
# was screened on seeds 0-2 (first greedy bound <= 2.939 m at updates 170, 130, 150 with 2e-3;
# 120, 140, 120 with 3e-3; 4e-3 on seeds 0-1: 110, 140; docs/design.md section 7). It trains on
# the final bound's bonus (shaping "terminal_bonus"), the quantity its benchmark scores: under
# exact shaping every step's bound counts, the last steps' moves weigh little, and the greedy
# stations drift along the forbidden disc's edge over an episode's last ~30 steps
# (docs/design.md section 6, "Potential-based shaping").
PRESETS["paper_fast"] = Preset(
    "paper_fast", dataclasses.replace(_paper_config(), env=_paper_config().env.fast(), hidden=32, n_epochs=1,
                                      n_minibatches=4, n_updates=400, shaping="terminal_bonus"),
    dataclasses.replace(_PAPER_HPARAMS, lr=3e-3),
    description="the paper's scenario trained for time to quality, ~5 minutes on 2 cores")

# paper_fast pipelined (TrainConfig.pipeline; dpdjax.stages): each update learns from the rollout
# the update before it collected while it collects the next one, the two halves side by side on
# two XLA host devices that share the machine's cores. The lag of one update is the learner's
# only change; an update took 378 against paper_fast's 520 ms (1.37x, best of four interleaved
# rounds, 2026-12-25 12:24 UTC; python -m benchmarks.pipeline_speedup --preset
# paper_fast_pipelined --base paper_fast), so it gets 1.3x the updates, 520. In the time-to-quality
# run that followed they took 189-209 s against paper_fast's 269-287 s for 400 (five seeds each,
# 33,371 against 18,240 env-steps/s), with the same time to the threshold and final bound
# (benchmarks/time_to_quality.py; benchmarks/README.md, "Time to quality").
PIPELINED_FAST_UPDATES = 520
PRESETS["paper_fast_pipelined"] = Preset(
    "paper_fast_pipelined", dataclasses.replace(PRESETS["paper_fast"].config, pipeline=True,
                                                n_updates=PIPELINED_FAST_UPDATES),
    PRESETS["paper_fast"].hparams,
    description="paper_fast pipelined over two devices (each update learns from the previous rollout), "
                "520 updates, ~200 s of training on 2 cores")


def _general_400_config(n_stations: int) -> TrainConfig:
    # The generalist's task: the paper's stations and moves on a distribution of maps (random
    # low-SNR regions, three of them cutting the ring of best positions, and a random emitter in
    # the central half of the map), scored on held-out maps. The central station broadcasts its
    # DPD estimate (EnvConfig.share_estimate) and each station sees its measured noise rise
    # (EnvConfig.measured_rise): the information the sense-and-search baseline
    # (dpdjax.baselines.adaptive) has and uses; the environment runs its fast kernels. Trained
    # with the paper's learner for 400 updates: the first generalist recipe (general_400).
    base = _paper_config()
    env = dataclasses.replace(base.env, n_stations=n_stations, share_estimate=True, measured_rise=True).fast()
    return dataclasses.replace(base, env=env, random_worlds=True, random_emitter=True, ring_regions=3,
                               n_updates=400)


def _general_2400_config(n_stations: int) -> TrainConfig:
    # The task of _general_400_config with paper_fast's learner (GRU / MLP width 32, one epoch in
    # four minibatches, _GENERAL_HPARAMS' three times the learning rate), 2,400 updates on the
    # final bound's bonus (shaping "terminal_bonus") and the parameters' moving average (rho
    # 0.97) as the policy: the recipe general_long_final found best
    # (docs/figures/generalization/curves/compare_recipes.md).
    return dataclasses.replace(_general_400_config(n_stations), hidden=32, n_epochs=1, n_minibatches=4,
                               n_updates=2400, param_average=0.97, shaping="terminal_bonus")


def _general_config(n_stations: int) -> TrainConfig:
    # The generalist as `general` trains it: _general_2400_config pipelined (TrainConfig.pipeline:
    # each update learns from the rollout of the update before it while its own rollout runs
    # beside the learning on a second device, dpdjax.stages), 3,200 updates in the wall 2,400
    # took unpipelined (general_pipelined below has the measurements).
    return dataclasses.replace(_general_2400_config(n_stations), pipeline=True, n_updates=3200)


_GENERAL_HPARAMS = dataclasses.replace(_PAPER_HPARAMS, lr=3e-3)
GENERAL_PRESETS = {3: "general", 4: "general_l4", 5: "general_l5"}  # station count -> preset
PRESETS.update({name: Preset(name, _general_config(L), _GENERAL_HPARAMS,
                             description=f"{L} stations on maps never seen (random regions and emitter), 3,200 "
                             "pipelined updates" + (", 26-29 min alone on 2 cores" if L == 3 else ""))
                for L, name in GENERAL_PRESETS.items()})
# The unpipelined recipe of 2,400 updates, kept to reproduce the results trained with it
# (general, general_l4 and general_l5 named it from 2026-12-24 to 2026-12-25; general_long_final
# is its 3-station preset, defined below with the recipes it was chosen from).
GENERAL_2400_PRESETS = {4: "general_l4_2400", 5: "general_l5_2400"}
PRESETS.update({name: Preset(name, _general_2400_config(L), _GENERAL_HPARAMS,
                             description=f"{L} stations on maps never seen, 2,400 updates unpipelined (general_l{L} "
                             "until 2026-12-25)")
                for L, name in GENERAL_2400_PRESETS.items()})
# The first recipe, kept to reproduce the results trained with it (general, general_l4 and
# general_l5 named it until 2026-12-24): the paper's learner (width 64, two epochs in two
# minibatches, lr 1e-3) for 400 updates under exact shaping.
GENERAL_400_PRESETS = {3: "general_400", 4: "general_l4_400", 5: "general_l5_400"}
PRESETS.update({name: Preset(name, _general_400_config(L), _PAPER_HPARAMS,
                             description=f"{L} stations on maps never seen, the first recipe: the paper's learner, 400 updates")
                for L, name in GENERAL_400_PRESETS.items()})
# The generalist trained the way paper_fast trains the paper's scenario: GRU / MLP width 32, one
# epoch in four minibatches, three times the learning rate, and three times the updates (1,200),
# with the parameters' moving average (rho 0.97) as the policy; about 2.5 times the updates per
# second of general_400's learner.
PRESETS["general_fast"] = Preset(
    "general_fast", dataclasses.replace(PRESETS["general_400"].config, hidden=32, n_epochs=1, n_minibatches=4,
                                        n_updates=1200, param_average=0.97),
    _GENERAL_HPARAMS,
    description="general_400 with paper_fast's learner, 1,200 updates and the parameters' average as the policy")
# The same, trained twice as long: general_fast's curves were still falling at update 1,200
# (seed 0: 1.163 there, 1.129 at 1,800). 663 s measured for 1,200 updates on one day suggested
# ~22 minutes for 2,400; general_long_final's learner, timed alone on another, ran 1.08
# updates/s (~37 minutes for 2,400) one morning and 28 min 37 s end to end that afternoon: the
# VM's speed moves, and 2,400 updates fit general's 30-minute budget only just.
PRESETS["general_long"] = Preset(
    "general_long", dataclasses.replace(PRESETS["general_fast"].config, n_updates=2400),
    PRESETS["general_fast"].hparams, description="general_fast trained for 2,400 updates")
# The same trained on the final bound's bonus (shaping "terminal_bonus", as paper_fast): under
# exact shaping general_fast's greedy geometry is best near step 25 and degrades to the end
# (held-out ratio 1.119 at step 25, 1.163 at step 100, seed 0), its stations pushing
# inwards on the forbidden disc's edge and sliding along it; the bonus weighs the final
# bound 1 / (1 - gamma) = 20 times at the last step.
PRESETS["general_final"] = Preset(
    "general_final", dataclasses.replace(PRESETS["general_fast"].config, shaping="terminal_bonus"),
    PRESETS["general_fast"].hparams, description="general_fast trained on the final bound's bonus (terminal_bonus)")
# Both: general_long's 2,400 updates on general_final's final-bound bonus. Three seeds each
# ended at 1.128 +- 0.004 (general_long) and 1.144 +- 0.006 (general_final) against
# general_fast's 1.163 +- 0.007 on the 256 held-out maps, and this one at 1.097 +- 0.001
# (five seeds: 1.098, 1.101, 1.096, 1.093, 1.095; 1.106-1.117 on 256 maps of another key chain;
# docs/figures/generalization/curves/compare_recipes.md): the best
# generalist so far, ~1 h per seed with three runs sharing the 2 cores; alone, end to end,
# 28 min 37 s (2026-12-24 13:03 UTC; 1,681 s of training), though a run alone earlier that day
# went at a pace that projects to ~37 min, and `--preset general` (the same program, the same
# parameters bit for bit) took 39 min 18 s at 15:58 UTC: inside general's 30-minute budget on
# the VM's faster hours only. Six seeds trained since (the tracker's sums stored: the same model
# to float32 rounding) score 1.097-1.149, 1.120 +- 0.007; two more of the former program 1.102,
# 1.084 (its seven 1.096 +- 0.002, Welch p = 0.018 against the six; README).
PRESETS["general_long_final"] = Preset(
    "general_long_final", dataclasses.replace(PRESETS["general_long"].config, shaping="terminal_bonus"),
    PRESETS["general_fast"].hparams,
    description="general_fast trained for 2,400 updates on the final bound's bonus (terminal_bonus)")
# general_long_final with its learning rate annealed over the second half (lr_decay_start 0.5:
# constant for 1,200 updates, then linear towards 0): its curves were still falling at the last
# update, and the moving average alone cannot take out the constant rate's update-to-update
# noise. The first 1,200 updates are general_long_final's (and general_final's) exactly. Three
# seeds: 1.110, 1.123, 1.075 on the 256 held-out maps (+0.004 +- 0.014 against the constant
# rate, Welch p = 0.79, not significant) and 1.106 +- 0.005 on fresh maps (key chain 9001).
PRESETS["general_long_final_decay"] = Preset(
    "general_long_final_decay", dataclasses.replace(PRESETS["general_long_final"].config, lr_decay_start=0.5),
    PRESETS["general_fast"].hparams,
    description="general_long_final with the learning rate annealed to 0 over the second half")
# general_long_final on 96 episodes per update instead of 128, in the same four minibatches
# (of 24): the same number of Adam steps on three quarters of the samples. An update's two
# halves, the rollout and the gradient steps, both cost about in proportion to the episodes on
# 2 cores (a 64-episode minibatch takes 1.7x a 32-episode one, 2026-12-24), so an update takes
# about 0.75x: a candidate for general's 30-minute budget. Measured: 0.513 against 0.732 s per
# update (1.43x, the two chunks alternated in one process, 2026-12-24), but three seeds ended at
# 1.120, 1.124, 1.105 on the 256 held-out maps, +0.020 +- 0.006 above general_long_final
# (Welch p = 0.068, 3 + 5 seeds) and every seed above the 1.10 target: not kept as general.
PRESETS["general_lean"] = Preset(
    "general_lean", dataclasses.replace(PRESETS["general_long_final"].config, n_envs=96),
    PRESETS["general_fast"].hparams,
    description="general_long_final on 96 episodes per update (four minibatches of 24)")
# general_long_final's recipe pipelined (TrainConfig.pipeline): each update learns from the
# rollout of the update before it, while its own rollout runs beside the learning on a second
# device (dpdjax.stages; XLA host devices on a CPU). An update then takes 0.7-0.77x the wall on
# 2 cores (397 against 574 ms and 346 against 450 ms, best of 4 interleaved rounds, 2026-12-25;
# benchmarks/pipeline_speedup.py; docs/design.md section 7, "Pipelined updates"), so 3,200
# updates fit general's budget where 2,400 did only on the VM's faster hours, and
# general_long_final's curves were still falling at its last update, 2,400. Seed 0 alone, end
# to end: 28 min 52 s, and 26 min 28 s as `--preset general` (the same parameters bit for
# bit); seeds 0-2 on the 256 held-out maps: 1.101, 1.096, 1.088, 1.095 +- 0.004 (README,
# "Maps never seen"; docs/figures/generalization/pipelined/). general since
# 2026-12-25 (the same TrainConfig and HParams); the name stays for the runs trained under it.
# Its naive seeds: 1.127, 1.152, 1.129 (messages vs naive Welch p = 0.024;
# docs/figures/generalization/general/).
PRESETS["general_pipelined"] = Preset(
    "general_pipelined", _general_config(3), _GENERAL_HPARAMS,
    description="general pipelined over two devices (each update learns from the previous rollout), 3,200 updates")
# The same learner with a critic that reads the truth while training (an asymmetric
# actor-critic, dpdjax.privileged): the policy still sees the observations alone.
PRESETS["general_truth"] = Preset(
    "general_truth", dataclasses.replace(PRESETS["general_fast"].config, critic_truth=True),
    PRESETS["general_fast"].hparams,
    description="general_fast with a critic that reads the truth while training (critic_truth)")
# The same with each station's memory of where it, and where any station, received best
# (EnvConfig.snr_memory): what a search needs to come back to, from measured SNRs only.
PRESETS["general_memory"] = Preset(
    "general_memory", dataclasses.replace(PRESETS["general_fast"].config, env=dataclasses.replace(
        PRESETS["general_fast"].config.env, snr_memory=True)), PRESETS["general_fast"].hparams,
    description="general_fast with each station's memory of its best-received spot (EnvConfig.snr_memory)")
# The generalist with the sense-and-search rule as one more action (EnvConfig.rule_action): each
# station may do what the rule does, and sees the rule's proposed move; learning has to find
# where to depart from it.
PRESETS["general_guided"] = Preset(
    "general_guided", dataclasses.replace(PRESETS["general_400"].config, env=dataclasses.replace(
        PRESETS["general_400"].config.env, rule_action=True)), _PAPER_HPARAMS,
    description="general_400 with the sense-and-search rule's move as one more action")
# The same, starting from the rule: the actor's initial logit of the rule action is 5, so the
# initial policy takes it with probability 0.82 and the initial greedy policy is the rule.
PRESETS["general_guided_prior"] = Preset(
    "general_guided_prior", dataclasses.replace(PRESETS["general_guided"].config, rule_prior=5.0), _PAPER_HPARAMS,
    description="general_guided with the policy started on the rule (rule_prior 5)")
# Closer to the rule: initial logit 8 (probability 0.99 of the rule's move) and a tenth of the
# paper presets' entropy bonus, so that exploration does not pull the policy off the rule.
PRESETS["general_guided_strong"] = Preset(
    "general_guided_strong", dataclasses.replace(PRESETS["general_guided"].config, rule_prior=8.0),
    dataclasses.replace(_PAPER_HPARAMS, ent_coef=0.003),
    description="general_guided started on the rule (rule_prior 8) with a tenth of the entropy bonus")
# Held near the rule: started on it (logit 5) and pulled back to it by a cross-entropy toward
# the rule action (weight 0.5), so the policy leaves the rule only where the advantages pay.
PRESETS["general_guided_imitate"] = Preset(
    "general_guided_imitate", dataclasses.replace(PRESETS["general_guided_prior"].config, rule_imitation=0.5),
    _PAPER_HPARAMS, description="general_guided_prior with a cross-entropy toward the rule action (weight 0.5)")
# A tenth of that weight: the cross-entropy (0.05) near the entropy bonus (0.03), so departures
# stay possible (at 0.5 the policy is the rule, deterministic, within 50 updates).
PRESETS["general_guided_imitate_weak"] = Preset(
    "general_guided_imitate_weak", dataclasses.replace(PRESETS["general_guided_prior"].config, rule_imitation=0.05),
    _PAPER_HPARAMS, description="general_guided_prior with a cross-entropy toward the rule action (weight 0.05)")
PRESETS["general_quick"] = Preset(
    "general_quick", dataclasses.replace(PRESETS["quick"].config, env=dataclasses.replace(
        PRESETS["quick"].config.env, share_estimate=True, measured_rise=True).fast(), random_worlds=True, random_emitter=True,
        ring_regions=3), description="the generalization experiment's quick preset: a tiny configuration for tests")


# Several emitters (paper eqs. 1-14 with H = 2): the paper's stations, moves and learner with
# one more station and the default map's second emitter 3.5 km east of the first
# (World.default(2)); the reward is -mean_h log10 B_h (EnvConfig.emitter_reward).
_H2_ENV = dict(n_stations=4, n_emitters=2)
PRESETS["paper_h2"] = Preset(
    "paper_h2", dataclasses.replace(_paper_config(), env=dataclasses.replace(_paper_config().env, **_H2_ENV)),
    _PAPER_HPARAMS, description="two emitters and four stations on the paper's map")
PRESETS["paper_h2_worst"] = Preset(
    "paper_h2_worst", dataclasses.replace(PRESETS["paper_h2"].config, env=dataclasses.replace(
        PRESETS["paper_h2"].config.env, emitter_reward="worst")),
    _PAPER_HPARAMS, description="paper_h2 with the worst emitter's bound as the reward (-max_h log10 B_h)")
PRESETS["h2_quick"] = Preset(
    "h2_quick", dataclasses.replace(PRESETS["quick"].config, env=dataclasses.replace(PRESETS["quick"].config.env,
                                                                                      **_H2_ENV)),
    description="the multi-emitter experiment's quick preset: a tiny configuration for tests")


def get_preset(name: str) -> Preset:
    """The preset called ``name``; a ValueError naming the field ``preset`` otherwise."""
    if name not in PRESETS:
        raise ValueError(f"preset: must be one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]


# ---------------------------------------------------------------------------------------
# JSON FORMS
# ---------------------------------------------------------------------------------------
def config_to_dict(config: TrainConfig) -> dict:
    """A TrainConfig as JSON-ready nested dicts (tuples become lists)."""
    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x
    return plain(dataclasses.asdict(config))


def config_from_dict(d: dict) -> TrainConfig:
    """Rebuild a TrainConfig from :func:`config_to_dict`'s form (unknown fields are an error
    naming them)."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    env_names = {f.name for f in dataclasses.fields(EnvConfig)}
    extra = sorted(set(d) - names) + sorted(f"env.{k}" for k in set(d.get("env", {})) - env_names)
    if extra:
        raise ValueError(f"config: unknown fields {extra}")
    d = dict(d)
    if isinstance(d.get("shaping"), bool):  # run directories written before shaping had variants
        d["shaping"] = "terminal_bonus" if d["shaping"] else "none"
    env = dict(d.get("env", {}))
    if "distances" in env:
        env["distances"] = tuple(env["distances"])
    return TrainConfig(**dict(d, env=EnvConfig(**env)))


def hparams_to_dict(hp: HParams) -> dict:
    """HParams as JSON: field name -> float."""
    return {f.name: float(getattr(hp, f.name)) for f in dataclasses.fields(hp)}


def hparams_from_dict(d: dict) -> HParams:
    """HParams from :func:`hparams_to_dict`'s form (missing fields take their defaults)."""
    names = {f.name for f in dataclasses.fields(HParams)}
    extra = sorted(set(d) - names)
    if extra:
        raise ValueError(f"hparams: unknown fields {extra}")
    return HParams(**{k: float(v) for k, v in d.items()})
