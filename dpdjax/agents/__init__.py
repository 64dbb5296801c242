"""Agents: GRU actor/critic networks, the VDN mixer, the IB message, and the losses.

Nothing here knows of the physics: inputs are feature arrays, outputs logits and values.
"""

from dpdjax.agents.losses import counterfactual_advantage, lambda_returns, policy_loss, td_loss
from dpdjax.agents.messaging import (MessageStats, gaussian_kl, message_distribution, message_size)
from dpdjax.agents.mixer import vdn_mix
from dpdjax.agents.networks import AgentNetworks, ActionDecoder, RecurrentHead

__all__ = ["RecurrentHead", "ActionDecoder", "AgentNetworks", "vdn_mix",
           "message_distribution", "gaussian_kl", "message_size", "MessageStats",
           "counterfactual_advantage", "lambda_returns", "policy_loss", "td_loss"]
