"""The sense-and-search rule's decisions: where each station goes next, from what it measures.

The rule (the non-learned baseline :func:`dpdjax.baselines.adaptive.sense_and_search`, and the
environment's optional rule action, ``EnvConfig.rule_action``) reads only what the agents
observe: each station's position and received SNR, and the central station's DPD estimate.

1. Every station heads for its slot on the ring of best free-space positions around the
   central station's current DPD estimate of the emitter: radius ``ring_factor x
   forbidden_radius``, slots 360/L degrees apart, rotated to the stations' bearings at the
   start (the least total turn).
2. It measures its own received SNR as it goes. Corrected for free-space loss to the
   estimate, c = SNR_dB + 20 log10(d), the SNR is the same everywhere outside low-SNR regions;
   the largest c any station has measured so far stands for that clear-sky level, and C - c is
   the station's measured noise rise.
3. On its slot, a station whose measured rise exceeds ``threshold_db`` searches along and
   around the ring: it visits candidate spots in a fixed order (offsets along the ring of
   0, +-1, +-2, +-3 ``step_deg``, then the same on rings ``radial_step_m`` and twice that
   farther out) until one measures clear, and stays there; when every spot has been tried it
   returns to the one that measured best.

Each decision is the action whose displacement lands nearest the wanted spot. This module
depends on nothing of the environment but the action displacements it is given.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

OFFSET_ORDER = (0, 1, -1, 2, -2, 3, -3)  # candidate offsets along the ring, in units of step_deg
N_RINGS = 3  # rings searched: the slot's and radial_step_m, 2 radial_step_m farther out


@struct.dataclass
class SearchConfig:
    """The rule's constants (static). The defaults were chosen on 32 maps x 4 starts of the
    ``general`` distribution from key chain 4242 (neither the training nor the held-out chain),
    by the mean ratio to the oracle: first step_deg {20, 30, 40} x threshold_db {3, 4} x
    radial_step_m {300, 400} (best 30, 4, 300: 1.24x), then ring_factor {1, 1.05} x
    arrive_m {60, 150} x threshold_db {3, 4} (1.0, 60, 4: 1.20x; the best, 1.0, 150, 4, was
    1.1994x against 1.1999x, a tie, and ends farther from the spot on a clear ring).

    Attributes:
      ring_factor: slot radius / forbidden radius (1: on the disc's edge, the free-space optimum;
        a spot inside the true disc is pushed onto its edge by the environment's move).
      threshold_db: measured noise rise above which a spot counts as low-SNR (the environment's
        ``in_low_snr`` uses 3 dB of true rise).
      step_deg: spacing of the candidate offsets along the ring, degrees.
      radial_step_m: spacing of the candidate rings, m.
      arrive_m: a station within this distance of its spot (or unable to get closer) has arrived.
    """

    ring_factor: float = struct.field(pytree_node=False, default=1.0)
    threshold_db: float = struct.field(pytree_node=False, default=4.0)
    step_deg: float = struct.field(pytree_node=False, default=30.0)
    radial_step_m: float = struct.field(pytree_node=False, default=300.0)
    arrive_m: float = struct.field(pytree_node=False, default=60.0)


@struct.dataclass
class SearchState:
    """The rule's memory of one episode.

    Attributes:
      slot: [L] rad, each station's bearing on the ring (set on the first step).
      candidate: [L] int32, the index of the spot being tried (``OFFSET_ORDER`` x ``N_RINGS``).
      best: [L] int32, the spot that measured best so far; best_rise: [L] dB, its measured rise.
      settled: [L] bool, the station measured a clear spot and stays there.
      clear_level: [] dB, the largest free-space-corrected SNR measured so far (C).
      started: [] bool, the slots are set.
    """

    slot: Array
    candidate: Array
    best: Array
    best_rise: Array
    settled: Array
    clear_level: Array
    started: Array


def init_search(n_stations: int) -> SearchState:
    L = n_stations
    return SearchState(slot=jnp.zeros((L,)), candidate=jnp.zeros((L,), jnp.int32), best=jnp.zeros((L,), jnp.int32),
                       best_rise=jnp.full((L,), jnp.inf), settled=jnp.zeros((L,), bool),
                       clear_level=jnp.asarray(-jnp.inf), started=jnp.asarray(False))


def ring_slots(bearings: Array) -> Array:
    """Evenly spaced slots (2 pi / L apart) rotated to the least total squared turn from
    ``bearings`` [L] rad; station l gets the slot of its rank in bearing order.  [L] rad."""
    L = bearings.shape[0]
    order = jnp.argsort(bearings)
    rank = jnp.argsort(order)
    spacing = 2 * jnp.pi * jnp.arange(L) / L
    d = bearings[order] - spacing  # each station's rotation if its slot were spacing[rank]
    phase = jnp.arctan2(jnp.mean(jnp.sin(d)), jnp.mean(jnp.cos(d)))  # circular mean
    return phase + spacing[rank]


def candidate_spot(estimate: Array, slot: Array, candidate: Array, radius: float, config: SearchConfig) -> Array:
    """Spot ``candidate`` [L] of each station's search around its ``slot`` [L].  [L, 2] m."""
    n_off = len(OFFSET_ORDER)
    offsets = jnp.asarray(OFFSET_ORDER, jnp.float32)[candidate % n_off]
    ring = candidate // n_off
    angle = slot + jnp.deg2rad(config.step_deg) * offsets
    r = radius + config.radial_step_m * ring
    return estimate + r[:, None] * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)


def decide(state: SearchState, stations: Array, snr_db: Array, estimate: Array, moves: Array, *,
           forbidden_radius: float, config: SearchConfig = SearchConfig()) -> Tuple[SearchState, Array]:
    """One decision of the rule for one episode: the new memory and the actions [L] int32.

    Args:
      state: the rule's memory (:func:`init_search` at the first decision).
      stations: [L, 2] m, the stations' own positions; snr_db: [L], their received SNR
        estimates, dB; estimate: [2] m, the central station's DPD estimate of the emitter.
      moves: [A, 2] m, the displacement of every action (``dpdjax.env.action_displacements``).
      forbidden_radius: m, the forbidden disc's radius (the ring's is ``ring_factor`` times it).
    """
    n_cand = len(OFFSET_ORDER) * N_RINGS
    rel = stations - estimate
    dist = jnp.maximum(jnp.linalg.norm(rel, axis=-1), 1.0)
    corrected = snr_db + 20.0 * jnp.log10(dist)
    clear = jnp.maximum(state.clear_level, jnp.max(corrected))
    rise = clear - corrected
    slot = jnp.where(state.started, state.slot, ring_slots(jnp.arctan2(rel[:, 1], rel[:, 0])))
    radius = config.ring_factor * forbidden_radius

    def nearest_action(target):  # [L, 2] -> ([L] actions, [L] remaining distance)
        miss = jnp.linalg.norm(stations[:, None, :] + moves[None] - target[:, None, :], axis=-1)  # [L, A]
        return jnp.argmin(miss, -1).astype(jnp.int32), jnp.min(miss, -1)

    spot = candidate_spot(estimate, slot, state.candidate, radius, config)
    _, left = nearest_action(spot)
    away = jnp.linalg.norm(stations - spot, axis=-1)
    arrived = (away < config.arrive_m) | (left >= away)
    arrived = arrived & state.started  # the first step only sets the slots
    # On its spot: record the measurement; clear -> settle; otherwise try the next spot, and
    # after the last one go back to the best.
    better = arrived & (rise < state.best_rise)
    best = jnp.where(better, state.candidate, state.best)
    best_rise = jnp.where(better, rise, state.best_rise)
    settled = state.settled | (arrived & (rise <= config.threshold_db))
    exhausted = state.candidate >= n_cand - 1
    searching = arrived & ~settled
    candidate = jnp.where(searching & ~exhausted, state.candidate + 1, state.candidate)
    candidate = jnp.where(searching & exhausted, best, candidate)
    settled = settled | (searching & exhausted)  # the best spot is final
    actions, _ = nearest_action(candidate_spot(estimate, slot, candidate, radius, config))
    new = SearchState(slot=slot, candidate=candidate, best=best, best_rise=best_rise, settled=settled,
                      clear_level=clear, started=jnp.asarray(True))
    return new, actions
