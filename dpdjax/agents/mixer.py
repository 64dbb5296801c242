"""Value mixers: VDN (eq. 19) and the QMIX monotonic mixer (eq. 18) as an option."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def vdn_mix(q_agents: jax.Array) -> jax.Array:
    """VDN, eq. 19: Q_tot = sum_i Q_i(rho_i, a_i).  [..., L] -> [...]."""
    return jnp.sum(q_agents, axis=-1)


class QMixer(nn.Module):
    """QMIX (Rashid et al. 2018): Q_tot = f(Q_1..Q_L; s), monotone in each Q_i.

    Hypernetworks map the global state to non-negative mixing weights (abs), so
    dQ_tot/dQ_i >= 0. __call__(q [..., L], state [..., S]) -> [...].
    """

    embed: int = 32

    @nn.compact
    def __call__(self, q, state):
        L = q.shape[-1]
        w1 = jnp.abs(nn.Dense(L * self.embed)(state)).reshape(q.shape[:-1] + (L, self.embed))
        b1 = nn.Dense(self.embed)(state)
        hidden = nn.elu(jnp.einsum("...l,...le->...e", q, w1) + b1)
        w2 = jnp.abs(nn.Dense(self.embed)(state))
        b2 = nn.Dense(1)(nn.relu(nn.Dense(self.embed)(state)))[..., 0]
        return jnp.sum(hidden * w2, -1) + b2
