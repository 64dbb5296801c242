"""GRU actor, GRU critic, the central station's message encoder, and the action decoder (Linen).

Every recurrent network is one step of a GRU (:class:`RecurrentHead`), applied over time by
the caller with ``jax.lax.scan``, so the rollout and the loss run exactly the same code. The
hidden state resets to zero where ``first`` is true, i.e. where the observation is the first
of a new episode (the done flag of the previous step). No RNG state lives in the modules:
message noise is passed in.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp


class RecurrentHead(nn.Module):
    """Dense -> GRU -> Dense -> Dense(out): one time step.

    __call__(h [..., H], x [..., D], first [...] bool) -> (h' [..., H], y [..., out]).
    With ``dueling`` the last layer has out + 1 units read as Q(a) = V + A(a) - mean_a A(a)
    (Wang et al. 2016): actions the TD loss has not visited yet stay near the state value
    instead of at their initial output, which keeps the eq. 25 advantage honest early on.
    """

    hidden: int
    out: int
    out_scale: float = 1.0
    dueling: bool = False
    out_bias: tuple = ()  # the last layer's initial bias per output (empty: zeros)

    @nn.compact
    def __call__(self, h, x, first):
        h = jnp.where(first[..., None], jnp.zeros_like(h), h)
        z = nn.relu(nn.Dense(self.hidden)(x))
        h, z = nn.GRUCell(features=self.hidden)(h, z)
        z = nn.relu(nn.Dense(self.hidden)(z))
        bias_init = nn.initializers.zeros_init() if not self.out_bias else (
            lambda key, shape, dtype=jnp.float32: jnp.asarray(self.out_bias, dtype).reshape(shape))
        y = nn.Dense(self.out + int(self.dueling), kernel_init=nn.initializers.orthogonal(self.out_scale),
                     bias_init=bias_init)(z)
        if self.dueling:
            adv = y[..., 1:]
            y = y[..., :1] + adv - jnp.mean(adv, axis=-1, keepdims=True)
        return h, y


class ActionDecoder(nn.Module):
    """q(a^v | m_c, rho^v): the variational decoder of the expressiveness term (eq. 22).

    __call__(x [..., D]) -> logits [..., A]; x is the message with a view of the vice station
    (its observation, or its actor's recurrent state: ``TrainConfig.decoder_input``).
    """

    hidden: int
    n_actions: int

    @nn.compact
    def __call__(self, x):
        z = nn.relu(nn.Dense(self.hidden)(x))
        z = nn.relu(nn.Dense(self.hidden)(z))
        return nn.Dense(self.n_actions)(z)


class AgentNetworks(NamedTuple):
    """The four modules of the method (parameters shared across stations, with a station id)."""

    actor: RecurrentHead  # logits over actions
    critic: RecurrentHead  # Q_i(rho_i, .) over actions
    encoder: RecurrentHead  # central station: (mu, log_std) of the message
    decoder: ActionDecoder


def make_networks(*, n_actions: int, hidden: int, message_dim: int, dueling: bool = True,
                  actor_bias: tuple = ()) -> AgentNetworks:
    """The four modules; ``dueling``: the critic's head as V + A - mean A (else plain Q outputs);
    ``actor_bias``: the actor's initial logits [n_actions] (empty: zeros)."""
    return AgentNetworks(
        actor=RecurrentHead(hidden=hidden, out=n_actions, out_scale=0.01, out_bias=tuple(actor_bias)),
        critic=RecurrentHead(hidden=hidden, out=n_actions, out_scale=0.1, dueling=dueling),
        encoder=RecurrentHead(hidden=hidden, out=2 * message_dim, out_scale=0.1),
        decoder=ActionDecoder(hidden=hidden, n_actions=n_actions),
    )
