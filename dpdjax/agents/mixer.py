"""The value mixer: VDN (eq. 19)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def vdn_mix(q_agents: jax.Array) -> jax.Array:
    """VDN, eq. 19: Q_tot = sum_i Q_i(rho_i, a_i).  [..., L] -> [...]."""
    return jnp.sum(q_agents, axis=-1)
