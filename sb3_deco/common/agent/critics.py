"""Critic networks of the Deco policies: the plain MLP, and two action-value critics that learn the own action apart.

A truncated critic ``Q̃^i(s, a^i)`` has to resolve how the agent's own action changes the return, an effect that
is often small beside how the state changes it. The decomposed critic learns the two apart::

    Q(x, a) = V(x) + A(x, a) − A(x, a₀)          (the own action a read as an input: Box actions)
    Q(x, ·) = V(x) + A(x, ·) − mean_b A(x, b)     (one output per own Discrete action)

``V`` reads only the critic's input without the action, so the state's share of the return cannot leak into a
slope in ``a``; the advantage head's last layer starts at zero, so ``Q`` starts flat in the own action and any slope
it has later was fitted. ``a₀`` is the centre of the action box. The centring only fixes how ``Q`` splits between
the heads: Eq. 5's advantage ``Q(x, a) − E_{b∼π} Q(x, b) = A(x, a) − E_{b∼π} A(x, b)`` is the same for any choice.
It is the dueling network of Wang et al. (2016), with the own action as the input for Box actions.

The compatible critic (Gaussian Box actions) takes the centring under ``π`` literally::

    Q(x, u) = V(x) + h(x) · z,    z = (u − m(o)) / σ(o)

with ``u`` the pre-squash action and ``m, σ`` the policy's Gaussian at the agent's observation, so that
``E_{b∼π} A(x, b) = 0`` in every state and Eq. 5's advantage is ``h(x) · z`` exactly. Its advantage features ``z``
are the mean's score ``σ ∇_m log π(u | o)``: those of compatible function approximation (Sutton et al., 2000).
They have mean zero under ``π`` in every state, so no part of the state's value can be fitted as a slope in the
action, whatever ``V``'s error; ``h(x)`` is the regression of the return on ``z``, a smoothed estimate of the
return's gradient along the action noise.
"""

from functools import partial

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

#: ``critic_architecture`` values of :class:`~sb3_deco.common.agent.policies.DecoPolicy`.
CRITIC_ARCHITECTURES = ("mlp", "decomposed", "compatible")


def initialise_heads(value: nn.Sequential, advantage: nn.Sequential, ortho_init: bool) -> None:
    """
    SB3's orthogonal initialisation of both heads (when asked), then the advantage head's last layer at zero, so
    that the critic starts flat in the own action.

    :param value: the state-value head
    :param advantage: the advantage head
    :param ortho_init: whether to initialise orthogonally (else torch's defaults stay)
    """
    if ortho_init:
        for head in (value, advantage):
            head.apply(partial(BasePolicy.init_weights, gain=np.sqrt(2)))
            head[-1].apply(partial(BasePolicy.init_weights, gain=1.0))
    last = advantage[-1]
    assert isinstance(last, nn.Linear)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)


class DecomposedQCritic(nn.Module):
    """
    ``Q(x, a) = V(x) + A(x, a) − A(x, a₀)``, or the dueling form with one output per Discrete action.

    :param input_dim: the critic's input size, the own action's encoding included where it is an input
    :param output_dim: ``n_actions`` for one output per Discrete action, 1 where the action is an input
    :param action_dim: the size of the own action's encoding at the end of the input (0 for the dueling form)
    :param reference_action: ``(action_dim,)`` the action ``a₀`` where ``A`` is zero (the box's centre)
    :param net_arch: hidden sizes of each head
    :param activation_fn: activation function
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        action_dim: int,
        reference_action: th.Tensor,
        net_arch: list[int],
        activation_fn: type[nn.Module],
    ):
        super().__init__()
        if (action_dim > 0) == (output_dim > 1) or action_dim >= input_dim:
            raise ValueError(
                "the decomposed critic reads the own action as its last inputs with one output, or has one output "
                f"per Discrete action; got input size {input_dim}, action size {action_dim}, {output_dim} outputs"
            )
        self.action_dim = action_dim
        self.value = nn.Sequential(*create_mlp(input_dim - action_dim, 1, net_arch, activation_fn))
        self.advantage = nn.Sequential(*create_mlp(input_dim, output_dim, net_arch, activation_fn))
        self.reference_action: th.Tensor
        self.register_buffer("reference_action", reference_action.reshape(-1).float())

    def initialise(self, ortho_init: bool) -> None:
        """:param ortho_init: SB3's orthogonal initialisation of both heads; the advantage head's last layer at 0"""
        initialise_heads(self.value, self.advantage, ortho_init)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        :param x: ``(batch, input_dim)`` critic inputs
        :return: ``(batch, output_dim)`` action values
        """
        if self.action_dim == 0:
            advantage = self.advantage(x)
            return self.value(x) + advantage - advantage.mean(dim=1, keepdim=True)
        state = x[:, : -self.action_dim]
        reference = th.cat([state, self.reference_action.expand(len(x), -1)], dim=1)
        return self.value(state) + self.advantage(x) - self.advantage(reference)


class CompatibleQCritic(nn.Module):
    """
    ``Q(x, z) = V(x) + h(x) · z``, with ``z`` the standardised pre-squash action (its last ``action_dim`` inputs).

    :param input_dim: the critic's input size, ``z`` included
    :param action_dim: the size of ``z``
    :param net_arch: hidden sizes of each head
    :param activation_fn: activation function
    """

    def __init__(self, input_dim: int, action_dim: int, net_arch: list[int], activation_fn: type[nn.Module]):
        super().__init__()
        if not 0 < action_dim < input_dim:
            raise ValueError(
                f"the compatible critic reads the own action as its last inputs, got {action_dim} of {input_dim}"
            )
        self.action_dim = action_dim
        self.value = nn.Sequential(*create_mlp(input_dim - action_dim, 1, net_arch, activation_fn))
        self.advantage = nn.Sequential(*create_mlp(input_dim - action_dim, action_dim, net_arch, activation_fn))

    def initialise(self, ortho_init: bool) -> None:
        """:param ortho_init: SB3's orthogonal initialisation of both heads; the advantage head's last layer at 0"""
        initialise_heads(self.value, self.advantage, ortho_init)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        :param x: ``(batch, input_dim)`` critic inputs, ``z`` last
        :return: ``(batch, 1)`` action values
        """
        state, z = x[:, : -self.action_dim], x[:, -self.action_dim :]
        return self.value(state) + (self.advantage(state) * z).sum(dim=1, keepdim=True)
