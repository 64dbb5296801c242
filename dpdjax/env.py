"""The multi-agent passive-location environment (paper sections 3.1, 4.1-4.2), gymnax style.

``LocationEnv(config)`` holds only static structure; ``reset(key, params)`` and
``step(key, state, actions, params)`` are pure, so one can vmap over keys (episodes) and over
``EnvParams`` (worlds) without code changes.

* Agents: L stations, one central (``config.central``). Each picks a discrete action
  a = (direction, distance): action 0 stays, action 1 + i + D*k moves ``distances[k]`` metres
  along direction 2 pi i / D (default D = 8 directions x (100, 300, 800) m + stay = 25 actions).
* Moves: the end position is clipped to the map, then, if inside the forbidden disc, pushed
  radially onto its boundary. Only end positions are constrained: stations shut their receivers
  off while moving (paper section 4.2).
* Starts: uniform within ``start_band`` metres of a uniformly chosen map edge (paper Fig. 3).
* Observations use only what the stations intercept and know of themselves: each station's
  received-SNR estimate and direction-cosine estimate (from its own signal statistic, with its
  own noise estimate from the data), its position, its array axis, the step. The central
  station also sees every station's features and the DPD estimate of the emitter from all
  signals: a whole-map grid search at reset, then warm-started Newton steps each step.
  Nothing in the observations is computed from the true emitter or the noise field.
  Options for maps never seen (the ``general`` presets): ``share_estimate`` broadcasts the
  central estimate to every station, ``measured_rise`` adds each station's measured noise rise,
  ``rule_action`` adds one action, "do what the sense-and-search rule does" (:mod:`dpdjax.rule`,
  run on the observations), and the rule's proposed move to every station's features;
  ``snr_memory`` adds where each station, and where any station, received best so far.
* Location systems (``EnvConfig.system``, docs/design.md section 4b): "dpd" (the paper's: known
  waveform and transmit time), "dpd_unknown_t0" (a fresh unknown transmit time at every
  interception; the central station estimates position and t0 jointly) and "aoa" (bearings
  only: each station sees an unknown Gaussian waveform and keeps only its sample covariance).
  The observations have the same fields in every system; the reward's bound is the system's.
* Several emitters (``EnvConfig.n_emitters`` = H >= 2, the paper's eqs. 1-14 with H
  transmitters; docs/design.md section 6): the world's H emitters (``World.with_emitters``)
  transmit known waveforms at once; each station's SNR and bearing features are per emitter
  (from its own eq. 12 column u_h), the central station locates every emitter at reset (a
  whole-map search per emitter, then joint Newton steps, :func:`dpdjax.estimator.estimate_multi`),
  tracks each from its own u_h (:func:`dpdjax.estimator.refine_each`) and sees all H
  estimates, and the bound B_t is the per-emitter bounds combined by ``emitter_reward``
  (:func:`dpdjax.crlb.combine_bounds`): "mean" gives r_t = -mean_h log10 B_h, "worst"
  r_t = -max_h log10 B_h.
* Reward (eq. 27, scalarised): r_t = -log10(B_t / 1 m), B_t = sqrt(trace CRLB) of the geometry
  after the move at the true emitter (the ``system``'s bound), capped at ``bound_cap``. The log makes a 10x better
  bound worth +1 wherever it happens, so early (far, tens of metres) and late (near, ~1 m)
  steps are equally well conditioned; it is monotone in the bound, so the optimal geometry is
  unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

import jax
import jax.numpy as jnp
from flax import struct

import dpdjax.systems as systems
from dpdjax.crlb import EMITTER_REWARDS, combine_bounds, error_bound, error_bounds, error_bounds_multi
from dpdjax.estimator import (DERIVATIVES, bearing_cosine, estimate_from_statistic, estimate_multi_from_statistic,
                              refine, refine_each)
from dpdjax.fastmath import check_trig
from dpdjax.fusion import materialized
from dpdjax.physics import MultiScenario, Scenario, World, effective_energy, sample_statistic, sample_statistic_multi
from dpdjax.rule import SearchState, decide, init_search

Array = jax.Array

N_AGENT_FEATURES = 7  # with one emitter: 5 + 2 per emitter (its SNR and bearing cosine)
N_SHARED_FEATURES = 2  # per emitter: (estimate - station) / h with ``share_estimate``
N_RULE_FEATURES = 2  # with ``rule_action``: the rule's proposed move / the longest move
N_MEMORY_FEATURES = 6  # with ``snr_memory``: own and any station's best spot and SNR, relative
# The environment's fast path: polynomial phase factors and the closed-form Newton step
# (benchmarks/breakdown.py times each against the reference; tests/test_fast_kernels.py compares).
FAST_KERNELS = dict(trig="polynomial", tracker_derivatives="horner", materialize=True, reset_search="horner",
                    bound_form="rational")
RESET_SEARCHES = ("fft", "horner")  # how the reset's grid search evaluates eq. 14 (dpdjax.estimator.COST_METHODS)
BOUND_FORMS = ("scenario", "rational")  # how the reward's bound is computed (EnvConfig.bound_form)
DISC_MOVES = ("project", "stop", "block")  # a move into a forbidden disc (EnvConfig.disc_moves)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static structure of the environment (hashable; shapes and loop lengths).

    Attributes:
      n_stations: L >= 2.
      central: index of the central station, 0 <= central < L.
      t_max: episode length in steps (paper: 100).
      n_directions: D, directions evenly spaced from +x.
      distances: move lengths, m (each > 0).
      start_band: stations start within this distance of the map edge, m.
      reset_resolution: grid spacing of the central DPD search at reset, m.
      n_track: Newton steps per env step for the warm-started DPD tracker.
      bound_cap: bounds are capped here before the log (m), keeping rewards finite.
      trig: how the signal model's and the tracker's phase factors are computed: "xla"
        (``jnp.exp``, the reference) or "polynomial" (:func:`dpdjax.fastmath.cis`, float32,
        ~1e-7 absolute, cheaper on CPU).
      tracker_derivatives: the tracker's Newton gradient and Hessian: "autodiff" (the
        reference), "closed_form" (:func:`dpdjax.estimator.neg_log_cost_derivatives`) or
        "horner" (the same closed form with its sums over bins by Horner's rule;
        :func:`dpdjax.estimator.refine`).
      reset_refine: Newton steps after the reset's grid search.
      reset_search: how the "dpd" system's reset grid search (one emitter or several; the
        other systems have searches of their own) evaluates eq. 14 at every grid point:
        "fft" (the FFT delay table with linear interpolation, ~0.5% accurate; the reference)
        or "horner" (the exact sum over bins by Horner's rule, one vectorised loop; see
        :func:`dpdjax.estimator.cost_from_statistic`).
      bound_form: how the reward's bound B_t is computed for the "dpd" system with one emitter
        (the other systems and H >= 2 have their own bounds): "scenario" (the closed form
        :func:`dpdjax.crlb.error_bound` of the true :class:`Scenario`; the reference) or
        "rational" (:func:`dpdjax.crlb.error_bounds` of the world and the stations: the same
        bound by per-station terms rational in the coordinates, equal to float32 rounding,
        whose arithmetic vectorises over the episodes of a ``jax.vmap``: 0.12 against 1.14 us an
        episode at 1,024 episodes, 0.03 against 0.98 at 4,096, timed alone on the 2-core VM).
      materialize: compute the sampled statistic once, as the output of a loop
        (:func:`dpdjax.fusion.materialized`), so that XLA cannot recompute it inside each
        consumer, and store its mean and normal draws before they are combined
        (``sample_statistic(..., materialize=True)``); the same numbers either way.
      system: the location system, one of :data:`dpdjax.systems.SYSTEMS`: "dpd" (default, the
        paper's), "dpd_unknown_t0" or "aoa" (module docstring). ``trig`` and
        ``tracker_derivatives`` select kernels of the dpd statistic and tracker; the other
        systems' trackers use autodiff.
      share_estimate: every station's features end with the central station's current DPD
        estimate relative to the station, (estimate - station) / h (two more features): the
        central station broadcasts its estimate (the generalist presets, where the emitter is
        unknown). False (default): only the central station sees the estimate (the paper).
      measured_rise: every station's features end with its measured noise rise / 20: the
        largest free-space-corrected SNR any station has measured so far in the episode
        (``EnvState.clear_level``) minus its own, SNR_dB + 20 log10(distance to the estimate),
        which is the same everywhere outside low-SNR regions (one more feature; what the
        sense-and-search rule computes, :mod:`dpdjax.baselines.adaptive`).
      n_emitters: H, the emitters the world holds (``World.n_emitters``; module docstring).
        H >= 2 needs ``system="dpd"`` and no ``measured_rise``; ``trig`` and
        ``tracker_derivatives`` then select the per-emitter tracker's kernels
        (:func:`dpdjax.estimator.refine_each`).
      emitter_reward: how the H per-emitter bounds make the reward's bound
        (:func:`dpdjax.crlb.combine_bounds`): "mean" (default, r = -mean_h log10 B_h) or
        "worst" (r = -max_h log10 B_h). No effect for H = 1.
      rule_action: one more action (the last, index ``n_actions - 1``): the move the
        sense-and-search rule (:func:`dpdjax.rule.decide`) chooses for that station, the rule
        run on the observations every step exactly as the baseline
        :func:`dpdjax.baselines.adaptive.sense_and_search` runs it (its memory in
        ``EnvState.rule``); every station's features end with the rule's proposed move /
        max(distances) (two more features). A policy that always takes it is that baseline. One
        emitter only.
      snr_memory: every station's features end with a memory of where it received best: the
        position at which it measured its highest SNR so far in the episode, relative to where it
        is now, (spot - station) / h, and that SNR minus its current one (dB / 20); then the same
        for the highest SNR any station has measured so far (six more features; before the
        rule's). Only measured SNRs and the stations' own positions enter
        (``EnvState.best_snr``, ``EnvState.best_spot``); the received SNR grows with the
        station's weight in the bound, so the memory points at the spots the bound favours
        among those visited. One emitter only.
      disc_moves: what a move that would end inside an emitter's forbidden disc does:
        "project" (the default) ends it at the nearest feasible point, on the disc's edge, so a
        push towards the emitter from the edge slides the station along it by the move's
        tangential part; "stop" ends it where its straight path first meets the disc's edge (a
        push towards the emitter from the edge leaves the station where it is, an approach
        stops on the edge where it arrives); "block" refuses it (the station stays where it
        was). Moves that end outside every disc go in every mode; then each is clipped to the map.

    ``EnvConfig().fast()`` is the same environment with the fast kernels
    (:data:`FAST_KERNELS`): the same model and observations to rounding, not the same bits.
    """

    n_stations: int = 3
    central: int = 0
    t_max: int = 100
    n_directions: int = 8
    distances: Tuple[float, ...] = (100.0, 300.0, 800.0)
    start_band: float = 500.0
    reset_resolution: float = 200.0
    n_track: int = 1
    bound_cap: float = 1e4
    trig: str = "xla"
    tracker_derivatives: str = "autodiff"
    reset_refine: int = 6
    materialize: bool = False
    system: str = "dpd"
    share_estimate: bool = False
    measured_rise: bool = False
    n_emitters: int = 1
    emitter_reward: str = "mean"
    rule_action: bool = False
    snr_memory: bool = False
    reset_search: str = "fft"
    bound_form: str = "scenario"
    disc_moves: str = "project"

    def __post_init__(self):
        def bad(field, msg):
            raise ValueError(f"{field}: {msg}")
        if not (isinstance(self.n_stations, int) and self.n_stations >= 2):
            bad("n_stations", f"must be an integer >= 2, got {self.n_stations!r}")
        if not (isinstance(self.central, int) and 0 <= self.central < self.n_stations):
            bad("central", f"must be an integer in [0, n_stations = {self.n_stations}), got {self.central!r}")
        if not (isinstance(self.t_max, int) and self.t_max >= 1):
            bad("t_max", f"must be an integer >= 1, got {self.t_max!r}")
        if not (isinstance(self.n_directions, int) and self.n_directions >= 1):
            bad("n_directions", f"must be an integer >= 1, got {self.n_directions!r}")
        if len(self.distances) < 1 or not all(float(d) > 0 for d in self.distances):
            bad("distances", f"must be a non-empty tuple of lengths > 0 m, got {self.distances!r}")
        if not self.start_band > 0:
            bad("start_band", f"must be > 0 m, got {self.start_band!r}")
        if not self.reset_resolution > 0:
            bad("reset_resolution", f"must be > 0 m, got {self.reset_resolution!r}")
        if not (isinstance(self.n_track, int) and self.n_track >= 0):
            bad("n_track", f"must be an integer >= 0, got {self.n_track!r}")
        if not self.bound_cap > 1:
            bad("bound_cap", f"must be > 1 m, got {self.bound_cap!r}")
        check_trig(self.trig)
        if self.tracker_derivatives not in DERIVATIVES:
            bad("tracker_derivatives", f"must be one of {DERIVATIVES}, got {self.tracker_derivatives!r}")
        if self.reset_search not in RESET_SEARCHES:
            bad("reset_search", f"must be one of {RESET_SEARCHES}, got {self.reset_search!r}")
        if self.bound_form not in BOUND_FORMS:
            bad("bound_form", f"must be one of {BOUND_FORMS}, got {self.bound_form!r}")
        if self.disc_moves not in DISC_MOVES:
            bad("disc_moves", f"must be one of {DISC_MOVES}, got {self.disc_moves!r}")
        if not (isinstance(self.reset_refine, int) and self.reset_refine >= 0):
            bad("reset_refine", f"must be an integer >= 0, got {self.reset_refine!r}")
        systems.check_system(self.system)
        for name in ("share_estimate", "measured_rise", "rule_action", "snr_memory"):
            if not isinstance(getattr(self, name), bool):
                bad(name, f"must be True or False, got {getattr(self, name)!r}")
        if not (isinstance(self.n_emitters, int) and not isinstance(self.n_emitters, bool) and self.n_emitters >= 1):
            bad("n_emitters", f"must be an integer >= 1, got {self.n_emitters!r}")
        if self.emitter_reward not in EMITTER_REWARDS:
            bad("emitter_reward", f"must be one of {EMITTER_REWARDS}, got {self.emitter_reward!r}")
        if self.n_emitters > 1 and self.system != "dpd":
            bad("system", f"several emitters (n_emitters = {self.n_emitters}) need system 'dpd', got {self.system!r}")
        if self.n_emitters > 1 and self.measured_rise:
            bad("measured_rise", f"is for one emitter, got n_emitters = {self.n_emitters}")
        if self.n_emitters > 1 and self.rule_action:
            bad("rule_action", f"is for one emitter, got n_emitters = {self.n_emitters}")
        if self.n_emitters > 1 and self.snr_memory:
            bad("snr_memory", f"is for one emitter, got n_emitters = {self.n_emitters}")

    def fast(self) -> "EnvConfig":
        """This configuration with the fast kernels (:data:`FAST_KERNELS`)."""
        return dataclasses.replace(self, **FAST_KERNELS)

    @property
    def n_actions(self) -> int:
        return self.n_moves + int(self.rule_action)

    @property
    def n_moves(self) -> int:
        """Actions that are moves (stay included): rows of :func:`action_displacements`."""
        return 1 + self.n_directions * len(self.distances)

    @property
    def agent_obs_size(self) -> int:
        H = self.n_emitters
        return (N_AGENT_FEATURES + 2 * (H - 1) + (N_SHARED_FEATURES * H if self.share_estimate else 0)
                + int(self.measured_rise) + N_MEMORY_FEATURES * int(self.snr_memory)
                + N_RULE_FEATURES * int(self.rule_action))

    @property
    def central_obs_size(self) -> int:
        return self.n_stations * self.agent_obs_size + 2 * self.n_emitters


@struct.dataclass
class EnvParams:
    """Traced environment parameters: the world (vmappable: a batch of maps)."""

    world: World


@struct.dataclass
class EnvState:
    """Environment state.

    Attributes:
      stations: [L, 2] m.
      estimate: [2] m, the central station's current DPD estimate ([H, 2] with H emitters).
      t: [] int32, steps taken.
      bound: [] m, error bound of the current geometry (H emitters: the combined bound,
        :func:`dpdjax.crlb.combine_bounds`).
      clear_level: [] dB, with ``measured_rise``: the largest free-space-corrected SNR measured
        so far (None otherwise).
      rule: with ``rule_action``: the sense-and-search rule's memory (None otherwise).
      rule_actions: [L] int32, with ``rule_action``: the moves the rule proposes for the next
        step (what the rule action does; None otherwise).
      best_snr: [L] dB, with ``snr_memory``: each station's highest measured SNR so far;
        best_spot: [L, 2] m, where it measured it (None otherwise).
    """

    stations: Array
    estimate: Array
    t: Array
    bound: Array
    clear_level: Array | None = None
    rule: SearchState | None = None
    rule_actions: Array | None = None
    best_snr: Array | None = None
    best_spot: Array | None = None


@struct.dataclass
class Observation:
    """What the agents see.

    Attributes:
      agents: [L, F] per-station features: x/h, y/h (h = half extent), t/t_max, received SNR
        estimate (dB/20), direction-cosine estimate, cos and sin of the array axis; with
        ``share_estimate``, then (estimate - station) / h; with ``measured_rise``, then the
        measured noise rise / 20; with ``snr_memory``, then (own best spot - station) / h, (own
        best SNR - SNR) dB / 20, (any station's best spot - station) / h, (the best SNR - SNR)
        dB / 20; with ``rule_action``, then the rule's proposed move / the longest move
        (F = 7 + 2 share_estimate + measured_rise + 6 snr_memory + 2 rule_action). With H emitters
        the SNR and the direction cosine are per emitter (H columns each) and the shared
        estimates are 2H columns (F = 5 + 2H + 2H share_estimate).
      central: [L*F + 2H] the central station's input: all stations' features and the DPD
        estimates / h (emitter-major).
    """

    agents: Array
    central: Array


def action_displacements(config: EnvConfig) -> Array:
    """Displacement of every move action.  [n_moves, 2] m (row 0 is stay; ``rule_action``'s
    extra action is not a fixed move)."""
    ang = 2 * jnp.pi * jnp.arange(config.n_directions) / config.n_directions
    unit = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)  # [D, 2]
    dist = jnp.asarray(config.distances)
    moves = (dist[:, None, None] * unit[None]).reshape(-1, 2)  # [len(dist) * D, 2]
    return jnp.concatenate([jnp.zeros((1, 2)), moves], 0)


def stop_at_discs(stations: Array, step: Array, world: World) -> Array:
    """Where moves from stations [L, 2] by ``step`` [L, 2] (m) end when each stops at the first
    point of its straight path on a forbidden disc's edge (``disc_moves="stop"``).  [L, 2] m.

    Only moves whose end lies inside a disc are shortened: to s* step, s* the smaller root
    in [0, 1] of |p + s step - c|^2 = r^2 (clipped at 0 for a station already on the edge,
    so a push inwards from the edge leaves it in place), and kept a hair outside, as
    :meth:`~dpdjax.physics.World.project` does.
    """
    r_min = world.forbidden_radius
    end = stations + step
    for centre in world.emitters:
        rel = stations - centre
        a = jnp.maximum(jnp.sum(step * step, -1), 1e-12)
        b = jnp.sum(rel * step, -1)
        c = jnp.sum(rel * rel, -1) - r_min ** 2
        s_hit = jnp.clip((-b - jnp.sqrt(jnp.maximum(b * b - a * c, 0.0))) / a, 0.0, 1.0)
        inside = jnp.sum((end - centre) ** 2, -1) < r_min ** 2
        stop = stations + (s_hit * (1.0 - 1e-6))[:, None] * step
        end = jnp.where(inside[:, None], stop, end)
    return end


def known_scenario(world: World, stations: Array, noise_hat: Array, unknown: float = float("nan")) -> Scenario:
    """What the stations know: geometry, array axes, waveform and their own noise estimates.

    The emitter and the gains are unknown: they are filled with ``unknown`` (NaN by default,
    so any computation that read them would poison the observations visibly).
    """
    L = stations.shape[0]
    return Scenario(stations=stations, array_angles=world.array_angles(stations),
                    emitter=jnp.full((2,), unknown, stations.dtype), freqs=world.freqs,
                    waveform=world.waveform, gains=jnp.full((L,), unknown, world.waveform.dtype),
                    noise_var=noise_hat, carrier_hz=world.carrier_hz, n_elements=world.n_elements)


def known_multi_scenario(world: World, stations: Array, noise_hat: Array,
                         unknown: float = float("nan")) -> MultiScenario:
    """:func:`known_scenario` for H emitters: their waveforms are known, their positions and the
    gains [L, H] are not (``unknown``, NaN by default)."""
    L, H = stations.shape[0], world.n_emitters
    return MultiScenario(stations=stations, array_angles=world.array_angles(stations),
                         emitters=jnp.full((H, 2), unknown, stations.dtype), freqs=world.freqs,
                         waveforms=world.waveforms, gains=jnp.full((L, H), unknown, world.waveform.dtype),
                         noise_var=noise_hat, carrier_hz=world.carrier_hz, n_elements=world.n_elements)


def multi_agent_features(u: Array, known: MultiScenario, t: Array, *, t_max: int, half_extent: float) -> Array:
    """:func:`agent_features` for H emitters from each station's eq. 12 columns u [H,L,J,M]: the
    received SNR and the direction cosine per emitter, from u_h, whose noise is
    sigma_l^2 / E_hj (:func:`dpdjax.physics.effective_energy`).  [L, 5 + 2H]."""
    e = effective_energy(known.waveforms).astype(known.noise_var.dtype)  # [H, J]
    s = jnp.sum(jnp.abs(known.waveforms) ** 2, axis=-1)  # [H, J]
    sig = jnp.mean(jnp.abs(u) ** 2 - known.noise_var[None, :, None, None] / e[:, None, :, None], axis=(2, 3))
    snr = sig * jnp.mean(s, axis=-1)[:, None] / known.n_snapshots / known.noise_var[None]  # [H, L]
    cos_hat = jax.vmap(lambda uh: bearing_cosine(uh, known))(u)  # [H, L]
    return station_features(known, t, snr.T, cos_hat.T, t_max=t_max, half_extent=half_extent)


def agent_features(u: Array, known: Scenario, t: Array, *, t_max: int, half_extent: float) -> Array:
    """Per-station features from each station's own statistic u [L,J,M] and knowledge.  [L, F]."""
    s_j = jnp.sum(jnp.abs(known.waveform) ** 2, axis=-1)
    K = known.n_snapshots
    sig_power = jnp.mean(jnp.abs(u) ** 2 - known.noise_var[:, None, None] / s_j[None, :, None], axis=(1, 2))
    snr = sig_power * jnp.mean(s_j) / K / known.noise_var
    return station_features(known, t, snr, bearing_cosine(u, known), t_max=t_max, half_extent=half_extent)


def aoa_agent_features(cov: Array, known: Scenario, t: Array, *, t_max: int, half_extent: float) -> Array:
    """Per-station features of the aoa system from each station's own sample covariance
    cov [L, M, M] (:func:`dpdjax.systems.aoa_measurements`).  [L, F]."""
    snr, cos_hat = systems.aoa_measurements(cov, known.noise_var, known)
    return station_features(known, t, snr, cos_hat, t_max=t_max, half_extent=half_extent)


def station_features(known: Scenario, t: Array, snr: Array, cos_hat: Array, *, t_max: int,
                     half_extent: float) -> Array:
    """Assemble the per-station features (see :class:`Observation`) from each station's received
    SNR estimate snr [L] (linear, per element per snapshot) and direction cosine cos_hat [L]
    ([L, H] each with H emitters).  [L, F]."""
    snr_db = 10 * jnp.log10(jnp.maximum(snr, 1e-3))
    L = known.stations.shape[0]
    ang = known.array_angles
    return jnp.concatenate([
        known.stations / half_extent,
        jnp.full((L, 1), t / t_max, known.stations.dtype),
        (snr_db / 20.0).reshape(L, -1),
        cos_hat.reshape(L, -1),
        jnp.cos(ang)[:, None],
        jnp.sin(ang)[:, None],
    ], axis=-1)


def _corrected_snr(feats: Array, known: Scenario, estimate: Array) -> Array:
    """Each station's measured SNR corrected for free-space loss to the estimate,
    SNR_dB + 20 log10(d / 1 m): the same everywhere outside low-SNR regions.  [L] dB."""
    dist = jnp.maximum(jnp.linalg.norm(known.stations - estimate, axis=-1), 1.0)
    return feats[:, 3] * 20.0 + 20.0 * jnp.log10(dist)


class LocationEnv:
    """The passive-location task: pure ``reset`` / ``step`` over :class:`EnvState`.

    Example:
      >>> env = LocationEnv(EnvConfig())
      >>> params = env.default_params()
      >>> obs, state = env.reset(jax.random.PRNGKey(0), params)
      >>> obs, state, reward, done, info = env.step(jax.random.PRNGKey(1), state,
      ...                                           jnp.zeros(3, jnp.int32), params)
    """

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self._multi = config.n_emitters > 1
        self._moves = action_displacements(config)
        self._bound = (error_bound if config.system == "dpd"
                       else lambda scenario: systems.error_bound(scenario, config.system))
        self._rational_bound = config.bound_form == "rational" and config.system == "dpd" and not self._multi

    def default_params(self) -> EnvParams:
        return EnvParams(world=World.default(self.config.n_emitters))

    def truth(self, world: World, stations: Array) -> Scenario | MultiScenario:
        """The true scenario of stations [L, 2] m: a :class:`Scenario`, or with H emitters a
        :class:`MultiScenario` (checks that the world holds ``n_emitters``)."""
        if world.n_emitters != self.config.n_emitters:
            raise ValueError(f"n_emitters: the environment is configured for {self.config.n_emitters} "
                             f"emitter(s), the world holds {world.n_emitters}")
        return world.multi_scenario(stations) if self._multi else world.scenario(stations)

    # -- pieces ------------------------------------------------------------------------
    def sample_starts(self, key: Array, world: World) -> Array:
        """Random positions within ``start_band`` of a random edge.  [L, 2] m."""
        L = self.config.n_stations
        h = world.half_extent
        k_side, k_along, k_in = jax.random.split(key, 3)
        side = jax.random.randint(k_side, (L,), 0, 4)
        along = jax.random.uniform(k_along, (L,), minval=-h, maxval=h)
        inward = h - jax.random.uniform(k_in, (L,), minval=0.0, maxval=self.config.start_band)
        # side 0: east (+x), 1: north, 2: west, 3: south
        x = jnp.select([side == 0, side == 1, side == 2], [inward, along, -inward], along)
        y = jnp.select([side == 0, side == 1, side == 2], [along, inward, along], -inward)
        return world.project(jnp.stack([x, y], -1))

    def known(self, world: World, stations: Array, noise_hat: Array) -> Scenario | MultiScenario:
        """What the stations know (:func:`known_scenario`; with H emitters
        :func:`known_multi_scenario`): NaN for the emitters and the gains."""
        return (known_multi_scenario if self._multi else known_scenario)(world, stations, noise_hat)

    def move(self, stations: Array, actions: Array, world: World) -> Array:
        """Apply discrete move actions [L] int to stations [L, 2]; end positions made feasible
        (``disc_moves``: a move into a forbidden disc projected onto its edge, stopped where
        its path meets the edge, or refused)."""
        step = self._moves[actions].astype(stations.dtype)
        target = stations + step
        if self.config.disc_moves == "block":
            into_disc = ~world.feasible(jnp.clip(target, -world.half_extent, world.half_extent))
            target = jnp.where(into_disc[..., None], stations, target)
        elif self.config.disc_moves == "stop":
            target = stop_at_discs(stations, step, world)
        return world.project(target)

    @property
    def rule_index(self) -> int:
        """The rule action's index (``rule_action``): the last action."""
        return self.config.n_moves

    def guide(self, memory: SearchState, obs: Observation, world: World) -> Tuple[SearchState, Observation, Array]:
        """With ``rule_action``: the sense-and-search rule's decision on the observation (read as
        :func:`dpdjax.baselines.adaptive.search_step` reads it), the observation with the rule's
        proposed moves appended to every station's features, and those moves [L] int32."""
        h = world.half_extent
        memory, proposal = decide(memory, obs.agents[:, 0:2] * h, obs.agents[:, 3] * 20.0, obs.central[-2:] * h,
                                  self._moves, forbidden_radius=world.forbidden_radius)
        move = self._moves[proposal] / max(self.config.distances)
        agents = jnp.concatenate([obs.agents, move.astype(obs.agents.dtype)], axis=-1)
        central = jnp.concatenate([agents.ravel(), obs.central[-2:]])
        return memory, Observation(agents=agents, central=central), proposal

    def reward(self, bound: Array) -> Array:
        """r = -log10(min(bound, cap) / 1 m)."""
        return -jnp.log10(jnp.minimum(bound, self.config.bound_cap))

    def bound(self, truth: Scenario | MultiScenario) -> Array:
        """The error bound of the true scenario under the configured system, m.  [] (H emitters:
        their bounds, each capped at ``bound_cap``, combined by ``emitter_reward``)."""
        if self._multi:
            return self.combine(error_bounds_multi(truth))
        return self._bound(truth)

    def true_bound(self, world: World, stations: Array, truth: Scenario | MultiScenario) -> Array:
        """The reward's bound B_t of stations [L, 2] m in ``world``, ``truth`` their true scenario
        (:meth:`truth`), m.  [] With ``bound_form="rational"`` (system "dpd", one emitter):
        :func:`dpdjax.crlb.error_bounds` of the world and the stations, else :meth:`bound`."""
        return error_bounds(world, stations) if self._rational_bound else self.bound(truth)

    def combine(self, emitter_bounds: Array) -> Array:
        """Per-emitter bounds [H] m -> the reward's bound [] m (each capped at ``bound_cap``,
        combined by ``emitter_reward``)."""
        return combine_bounds(emitter_bounds, self.config.emitter_reward, self.config.bound_cap)

    def sense(self, key: Array, world: World, truth: Scenario) -> Tuple[Array, Scenario]:
        """Sample what the stations intercept in the true scenario and what they know
        (:func:`known_scenario`, with each station's own noise estimate).

        The data: "dpd", the DPD statistics u [L, J, M] (:func:`dpdjax.physics.sample_statistic`);
        "dpd_unknown_t0", the same with a transmit time drawn uniformly over the delay period
        1/df at every call (:func:`dpdjax.systems.apply_transmit_time`); "aoa", the sample
        covariances [L, M, M] (:func:`dpdjax.systems.sample_covariance_aoa`), the noise from
        their smallest eigenvalues. With H emitters: eq. 12's columns U [H, L, J, M]
        (:func:`dpdjax.physics.sample_statistic_multi`)."""
        system, trig = self.config.system, self.config.trig
        if self._multi:
            draw = lambda: sample_statistic_multi(key, truth)
            data, noise_hat = materialized(draw) if self.config.materialize else draw()
            return data, self.known(world, truth.stations, noise_hat)
        if system == "aoa":
            def draw():
                cov = systems.sample_covariance_aoa(key, truth)
                return cov, systems.aoa_noise_estimate(cov)
        elif system == "dpd_unknown_t0":
            def draw():
                k_u, k_t0 = jax.random.split(key)
                u, noise_hat = sample_statistic(k_u, truth, trig, self.config.materialize)
                period = 1.0 / (world.freqs[1] - world.freqs[0])
                t0 = jax.random.uniform(k_t0, (), period.dtype, 0.0, period)
                return systems.apply_transmit_time(u, world.freqs, t0), noise_hat
        else:
            draw = lambda: sample_statistic(key, truth, trig, self.config.materialize)
        data, noise_hat = materialized(draw) if self.config.materialize else draw()
        return data, self.known(world, truth.stations, noise_hat)

    def locate(self, data: Array, known: Scenario, world: World) -> Array:
        """The central station's whole-map estimate of the emitter at reset (grid search at
        ``reset_resolution``, then ``reset_refine`` Newton steps) with the system's estimator.  [2] m."""
        h, c = world.half_extent, self.config
        bounds = ((-h, h), (-h, h))
        if self._multi:  # every emitter from its own u_h, then all jointly: [H, 2]
            return estimate_multi_from_statistic(data, known, bounds=bounds, resolution=c.reset_resolution,
                                                 n_refine=c.reset_refine, n_joint=c.reset_refine,
                                                 method=c.reset_search)
        if c.system == "dpd_unknown_t0":
            return systems.estimate_unknown_t0(data, known, bounds=bounds, resolution=c.reset_resolution,
                                               n_refine=c.reset_refine)[0]
        if c.system == "aoa":
            return systems.estimate_aoa_from_covariance(data, known, bounds=bounds, resolution=c.reset_resolution,
                                                        n_refine=c.reset_refine)
        return estimate_from_statistic(data, known, bounds=bounds, resolution=c.reset_resolution,
                                       n_refine=c.reset_refine, method=c.reset_search, trig=c.trig,
                                       derivatives=c.tracker_derivatives)

    def track(self, u: Array, known: Scenario, estimate: Array, world: World) -> Array:
        """The central station's warm-started tracker: ``n_track`` Newton steps from the last
        estimate [2] m with the system's likelihood (kept if the step fails)."""
        h, c = world.half_extent, self.config
        bounds = ((-h, h), (-h, h))
        if self._multi:
            new = refine_each(u, known, estimate, radius=200.0, n_iter=c.n_track, bounds=bounds,
                              derivatives=c.tracker_derivatives, trig=c.trig)
        elif c.system == "dpd_unknown_t0":
            new = systems.track_unknown_t0(u, known, estimate, bounds=bounds, n_iter=c.n_track)
        elif c.system == "aoa":
            new = systems.track_aoa(u, known, estimate, bounds=bounds, n_iter=c.n_track)
        else:
            new = refine(u, known, estimate, radius=200.0, n_iter=c.n_track, bounds=bounds,
                         derivatives=c.tracker_derivatives, trig=c.trig)
        return jnp.where(jnp.all(jnp.isfinite(new)), new, estimate)

    def _features(self, u: Array, known: Scenario, t: Array, world: World) -> Array:
        features = (multi_agent_features if self._multi else
                    aoa_agent_features if self.config.system == "aoa" else agent_features)
        return features(u, known, t, t_max=self.config.t_max, half_extent=world.half_extent)

    def clear_level(self, u: Array, known: Scenario, t: Array, estimate: Array, world: World,
                    previous: Array | None = None) -> Array | None:
        """With ``measured_rise``: the largest free-space-corrected SNR (dB) measured so far,
        ``previous`` (None at reset) updated with this interception's stations; else None."""
        if not self.config.measured_rise:
            return None
        return self._clear_level(self._features(u, known, t, world), known, estimate, previous)

    @staticmethod
    def _clear_level(feats: Array, known: Scenario, estimate: Array, previous: Array | None) -> Array:
        """:meth:`clear_level` from this interception's features ``feats`` [L, F]."""
        level = jnp.max(_corrected_snr(feats, known, estimate))
        return level if previous is None else jnp.maximum(previous, level)

    def snr_memory(self, u: Array, known: Scenario, t: Array, world: World,
                   previous: Tuple[Array, Array] | None = None) -> Tuple[Array | None, Array | None]:
        """With ``snr_memory``: each station's highest measured SNR so far [L] (dB) and where it
        measured it [L, 2] (m), ``previous`` (None at reset) updated with this interception;
        else (None, None)."""
        if not self.config.snr_memory:
            return None, None
        return self._snr_memory(self._features(u, known, t, world), known, previous)

    @staticmethod
    def _snr_memory(feats: Array, known: Scenario, previous: Tuple[Array, Array] | None) -> Tuple[Array, Array]:
        """:meth:`snr_memory` from this interception's features ``feats`` [L, F]."""
        snr_db = feats[:, 3] * 20.0
        if previous is None:
            return snr_db, known.stations
        best, spot = previous
        better = snr_db > best
        return jnp.where(better, snr_db, best), jnp.where(better[:, None], known.stations, spot)

    def observe(self, u: Array, known: Scenario, t: Array, estimate: Array, world: World,
                clear_level: Array | None = None, memory: Tuple[Array, Array] | None = None) -> Observation:
        """The agents' observations from the intercepted data, the step and the central
        estimate; ``clear_level``: the previous :meth:`clear_level` (``measured_rise``; None at
        reset); ``memory``: the previous :meth:`snr_memory` (``snr_memory``; None at reset)."""
        feats = self._features(u, known, t, world)
        level, best_snr, best_spot = self._memories(feats, known, estimate, clear_level, memory)
        return self._observation(feats, known, estimate, world, level, (best_snr, best_spot))

    def _memories(self, feats: Array, known: Scenario, estimate: Array, clear_level: Array | None,
                  memory: Tuple[Array, Array] | None) -> Tuple[Array | None, Array | None, Array | None]:
        """The clear level and the best SNR and spot (each None where its feature is off),
        the previous ones (None at reset) updated with this interception's features ``feats``."""
        level = self._clear_level(feats, known, estimate, clear_level) if self.config.measured_rise else None
        best_snr, best_spot = self._snr_memory(feats, known, memory) if self.config.snr_memory else (None, None)
        return level, best_snr, best_spot

    def _observation(self, feats: Array, known: Scenario, estimate: Array, world: World,
                     level: Array | None, memory: Tuple[Array, Array] | None) -> Observation:
        """:meth:`observe` from this interception's features ``feats`` [L, F] and the memories
        already updated with it (``level``: the clear level; ``memory``: best SNR and spot)."""
        extra = []
        if self.config.share_estimate:
            rel = (estimate[None] - known.stations[:, None]).reshape(known.stations.shape[0], -1) if self._multi \
                else estimate - known.stations
            extra.append(rel / world.half_extent)
        if self.config.measured_rise:
            extra.append(((level - _corrected_snr(feats, known, estimate)) / 20.0)[:, None])
        if self.config.snr_memory:
            best, spot = memory
            h, snr_db = world.half_extent, feats[:, 3] * 20.0
            g = jnp.argmax(best)
            extra += [(spot - known.stations) / h, ((best - snr_db) / 20.0)[:, None],
                      (spot[g] - known.stations) / h, ((best[g] - snr_db) / 20.0)[:, None]]
        if extra:
            feats = jnp.concatenate([feats, *extra], axis=-1)
        central = jnp.concatenate([feats.ravel(), estimate.ravel() / world.half_extent])
        return Observation(agents=feats, central=central)

    # -- API ---------------------------------------------------------------------------
    def reset(self, key: Array, params: EnvParams) -> Tuple[Observation, EnvState]:
        world = params.world
        k_start, k_sense = jax.random.split(key)
        stations = self.sample_starts(k_start, world)
        truth = self.truth(world, stations)  # built once: signals and reward share it
        u, known = self.sense(k_sense, world, truth)
        estimate = self.locate(u, known, world)
        t = jnp.zeros((), jnp.int32)
        feats = self._features(u, known, t, world)
        level, best_snr, best_spot = self._memories(feats, known, estimate, None, None)
        state = EnvState(stations=stations, estimate=estimate, t=t, bound=self.true_bound(world, stations, truth),
                         clear_level=level, best_snr=best_snr, best_spot=best_spot)
        obs = self._observation(feats, known, estimate, world, level, (best_snr, best_spot))
        if self.config.rule_action:
            memory, obs, proposal = self.guide(init_search(self.config.n_stations), obs, world)
            state = state.replace(rule=memory, rule_actions=proposal)
        return obs, state

    def step(self, key: Array, state: EnvState, actions: Array, params: EnvParams
             ) -> Tuple[Observation, EnvState, Array, Array, Dict[str, Array]]:
        world = params.world
        if self.config.rule_action:
            actions = jnp.where(actions == self.rule_index, state.rule_actions, actions)
        stations = self.move(state.stations, actions, world)
        truth = self.truth(world, stations)
        u, known = self.sense(key, world, truth)
        estimate = self.track(u, known, state.estimate, world)
        t = state.t + 1
        emitter_bounds = error_bounds_multi(truth) if self._multi else None  # [H] m, computed once
        bound = self.true_bound(world, stations, truth) if emitter_bounds is None else self.combine(emitter_bounds)
        previous = None if state.best_snr is None else (state.best_snr, state.best_spot)
        feats = self._features(u, known, t, world)
        level, best_snr, best_spot = self._memories(feats, known, estimate, state.clear_level, previous)
        new_state = EnvState(stations=stations, estimate=estimate, t=t, bound=bound,
                             clear_level=level, best_snr=best_snr, best_spot=best_spot)
        obs = self._observation(feats, known, estimate, world, level, (best_snr, best_spot))
        if self.config.rule_action:
            memory, obs, proposal = self.guide(state.rule, obs, world)
            new_state = new_state.replace(rule=memory, rule_actions=proposal)
        done = t >= self.config.t_max
        error = (jnp.mean(jnp.linalg.norm(estimate - world.emitters, axis=-1)) if self._multi  # mean over emitters
                 else jnp.linalg.norm(estimate - world.emitter))
        info = {
            "bound": bound,
            "estimate_error": error,
            "in_low_snr": world.in_low_snr(stations),
        }
        if self._multi:
            info["emitter_bounds"] = emitter_bounds
        return obs, new_state, self.reward(bound), done, info


def random_rollout(env: LocationEnv, params: EnvParams, key: Array, *, n_envs: int, steps: int) -> Array:
    """``n_envs`` episodes of ``steps`` steps under the uniform random policy, every episode on
    ``params``' world; returns the mean reward per step [steps]. Observations and the DPD
    estimate are consumed, so that XLA cannot drop them as dead code (for throughput
    measurements: one env-step is one step of one episode). Jit it with static sizes."""
    k0, key = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n_envs), params)

    def body(state, k):
        ka, ks = jax.random.split(k)
        a = jax.random.randint(ka, (n_envs, env.config.n_stations), 0, env.config.n_actions)
        obs, state, r, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, n_envs),
                                                                               state, a, params)
        return state, r.mean() + 0.0 * (obs.central.sum() + obs.agents.sum() + state.estimate.sum())

    return jax.lax.scan(body, state, jax.random.split(key, steps))[1]
