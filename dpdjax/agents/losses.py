"""Losses of the VDN actor-critic (eqs. 20, 24-26).

* TD loss (eq. 20) on Q_tot = sum_i Q_i(rho_i, a_i) (VDN), with TD(lambda) targets built from
  the rollout's rewards and the expected next value E_pi Q_tot(rho', a') = sum_i sum_a
  pi_i(a | rho'_i) Q_i(rho'_i, a) (expected SARSA: the a' of eq. 20 averaged under the policy),
  no bootstrap past a terminal step; targets come from the parameters before the update and
  are held fixed (stop-gradient).
* Advantage (eq. 25): A_i = Q_i(rho_i, a_i) - sum_a' pi_i(a' | rho_i) Q_i(rho_i, a').
* Policy gradient (eqs. 24, 26): -E[ratio * A] with a PPO-style clipped ratio (identical to
  -E[log pi * A] at the first step on fresh data), minus an entropy bonus.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def counterfactual_advantage(q: jax.Array, pi: jax.Array, actions: jax.Array) -> jax.Array:
    """Eq. 25: Q_i(a_i) - sum_a pi_i(a) Q_i(a).  q, pi [..., A], actions [...] int -> [...]."""
    q_taken = jnp.take_along_axis(q, actions[..., None], axis=-1)[..., 0]
    return q_taken - jnp.sum(pi * q, axis=-1)


def lambda_returns(rewards: jax.Array, dones: jax.Array, next_values: jax.Array, *,
                   gamma: float | jax.Array, lam: float | jax.Array) -> jax.Array:
    """TD(lambda) returns over time (axis 0), no bootstrap through ``dones``.

    G_t = r_t + gamma (1 - d_t) [ (1 - lam) V_{t+1} + lam G_{t+1} ], with G_T = V_T beyond the
    last step. rewards, dones, next_values: [T, ...] (next_values[t] = V(rho_{t+1})).
    """
    def body(g_next, inp):
        r, d, v_next = inp
        g = r + gamma * (1.0 - d) * ((1.0 - lam) * v_next + lam * g_next)
        return g, g

    _, g = jax.lax.scan(body, next_values[-1], (rewards, dones.astype(rewards.dtype), next_values), reverse=True)
    return g


def td_loss(q_tot: jax.Array, targets: jax.Array) -> jax.Array:
    """Eq. 20: mean (y - Q_tot)^2 with fixed targets y."""
    return jnp.mean((jax.lax.stop_gradient(targets) - q_tot) ** 2)


def policy_loss(logits: jax.Array, actions: jax.Array, old_log_probs: jax.Array, advantages: jax.Array,
                *, clip_eps: float | jax.Array, ent_coef: float | jax.Array):
    """Clipped policy-gradient loss with entropy bonus.

    logits [..., A], actions/old_log_probs/advantages [...]. Returns (loss, (entropy, approx_kl)).
    """
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, actions[..., None], axis=-1)[..., 0]
    ratio = jnp.exp(logp - old_log_probs)
    adv = jax.lax.stop_gradient(advantages)
    pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv))
    entropy = -jnp.mean(jnp.sum(jnp.exp(logp_all) * logp_all, -1))
    approx_kl = jnp.mean(old_log_probs - logp)
    return pg - ent_coef * entropy, (entropy, approx_kl)
