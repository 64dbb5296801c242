"""What the critic may read of the truth during training (an asymmetric actor-critic).

Only the learner's critic reads these features, and only while training: the actor, the
message encoder and every evaluation see the observations alone, so a deployed policy
knows nothing the stations cannot measure (docs/design.md section 7). The critic is thrown
away after training; what it gains is a value that does not have to guess the map. On
random maps the state's value depends on the unknown noise field and emitter, and a critic
that must infer them from the station's observations alone makes noisy advantages; with
the truth beside its inputs the critic's Q_i(rho_i, a) can say which moves improve the bound
(Pinto et al. 2018, "Asymmetric actor critic for image-based robot learning").

Per station l (``TrainConfig.critic_truth``), with h the map's half extent and B the
reward's bound (:meth:`dpdjax.env.LocationEnv.true_bound`, capped at ``bound_cap``):

  0-1  d log10 B / d s_l times ``STEP_M``: the change of log10 B a ``STEP_M`` move of station
       l alone would make, to first order, along x and y;
  2    log10 B of the present geometry (the same for every station);
  3    the true noise rise at s_l, dB / 20;
  4-5  d (noise rise dB / 20) / d s_l times ``STEP_M``;
  6-7  (emitter - s_l) / h, the true emitter (with H emitters, their mean).

Every feature is clipped to [-``CLIP``, ``CLIP``] (the gradients can be large next to the
emitter's exclusion disc).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

STEP_M = 300.0  # m, the middle move distance of the paper presets
CLIP = 5.0
SIZE = 8  # features per station


def critic_truth(env, world, stations: Array) -> Array:
    """The critic's truth features of one episode's geometry.

    env: the :class:`~dpdjax.env.LocationEnv`; world: its :class:`~dpdjax.physics.World`;
    stations [L, 2] m.  -> [L, SIZE] (see the module docstring). Differentiable, jittable,
    vmappable over episodes.
    """
    cap = env.config.bound_cap

    def log_bound(st):
        return jnp.log10(jnp.minimum(env.true_bound(world, st, env.truth(world, st)), cap))

    def rise(st):  # [L] dB / 20
        return world.noise_db(st) / 20.0

    log_b, grad_b = jax.value_and_grad(log_bound)(stations)  # [], [L, 2] per m
    rise_now = rise(stations)
    # d rise_l / d s_l: each station's rise depends on its own position only
    grad_rise = jax.grad(lambda st: jnp.sum(rise(st)))(stations)  # [L, 2] per m
    emitter = jnp.mean(world.emitters, axis=0)  # [2]: the emitter, or the mean of H
    L = stations.shape[0]
    feats = jnp.concatenate([
        grad_b * STEP_M,
        jnp.broadcast_to(log_b, (L, 1)),
        rise_now[:, None],
        grad_rise * STEP_M,
        (emitter[None, :] - stations) / world.half_extent,
    ], axis=-1)
    return jnp.clip(jnp.nan_to_num(feats), -CLIP, CLIP).astype(stations.dtype)
