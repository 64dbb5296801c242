"""The central station's message and its information bottleneck (eqs. 21-23).

The message is Gaussian, m_c = mu + sigma * eps (distrax, reparameterised). Following the
variational bounds of NDQ (Wang et al., ICLR 2020) and VIB (Alemi et al., 2017):

    I(m_c; rho)  <= E KL( N(mu, sigma^2) || N(0, s^2 I) )         (compression)
    I(m_c; a^v)  >= H(a^v) + E log q(a^v | m_c, rho^v)            (expressiveness)

so L_IB = -E log q(a^v | m_c, rho^v) + beta E KL, and L = L_TD + lambda L_IB (eq. 23).
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def message_distribution(encoder_out: jax.Array) -> distrax.MultivariateNormalDiag:
    """The message posterior from the encoder output [..., 2d] = (mu, log_std)."""
    mu, log_std = jnp.split(encoder_out, 2, axis=-1)
    log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
    return distrax.MultivariateNormalDiag(mu, jnp.exp(log_std))


def sample_message(encoder_out: jax.Array, eps: jax.Array) -> jax.Array:
    """Reparameterised sample m = mu + sigma * eps, eps ~ N(0, I) given.  [..., d]."""
    dist = message_distribution(encoder_out)
    return dist.loc + dist.scale_diag * eps


def gaussian_kl(encoder_out: jax.Array, prior_std: float | jax.Array = 1.0) -> jax.Array:
    """Per-dimension KL( N(mu, sigma^2) || N(0, s^2) ) in nats.  [..., d].

    Closed form: log(s / sigma) + (sigma^2 + mu^2) / (2 s^2) - 1/2 (zero iff mu = 0, sigma = s).
    """
    dist = message_distribution(encoder_out)
    prior = distrax.Normal(jnp.zeros_like(dist.loc), prior_std * jnp.ones_like(dist.loc))
    post = distrax.Normal(dist.loc, dist.scale_diag)
    return post.kl_divergence(prior)


class MessageStats(NamedTuple):
    """Message-size summary: mean KL per dimension (nats) and derived sizes."""

    kl_per_dim: jax.Array  # [d] nats
    active_dims: jax.Array  # [] dims with mean KL above the threshold
    bits: jax.Array  # [] total mean KL in bits: the rate of the message


def message_size(kl_per_dim: jax.Array, threshold_nats: float = 0.05) -> MessageStats:
    """Summarise per-dimension KL [..., d] (averaged over leading axes) as a message size."""
    kl = jnp.mean(kl_per_dim.reshape(-1, kl_per_dim.shape[-1]), axis=0)
    return MessageStats(kl_per_dim=kl, active_dims=jnp.sum(kl > threshold_nats),
                        bits=jnp.sum(kl) / jnp.log(2.0))
