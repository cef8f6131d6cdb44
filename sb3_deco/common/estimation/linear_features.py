"""Linear reward models on fixed feature tables: the function approximation of the paper's Sec. 5.1.

On a finite MDP whose state is a ``Discrete(S)`` index (one-hot in every model input), every linear model
looks its features up in a table:

- the actor, a Boltzmann policy ``π(b | s) ∝ exp(θ · f(s, b))``
  (:class:`~sb3_deco.common.agent.linear_policy.LinearFeaturePolicy`);
- the truncated critic ``Q̃(s, b) = ω_b · ϕ(s)`` (``ϕ(s) ⊗ onehot(b)``) and ``V(s) = ν · ϕ(s)``;
- the joint critic ``Q(s, a) = w · φ(s, a)``, evaluated at ``(b, a^{-i})`` for the counterfactual baseline;
- the reward estimators ``R(s, a; λ) = λ · φ(s, a)`` and ``R(s, a^i; ζ) = ζ · f(s, a^i)``
  (:class:`FeatureTableRegressor`, ``estimator_kwargs={"architecture": "features", ...}``).

All parameters start at zero (the uniform policy). The paper leaves the features' use open; these are the
choices of docs/algorithms.md. :mod:`sb3_deco.contrib.linear.batched_team` runs the same models batched over agents.
"""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn

from sb3_deco.common.estimation.networks import RewardEstimator


def feature_logits(features: th.Tensor, theta: th.Tensor) -> th.Tensor:
    """
    Logits of a Boltzmann policy linear in action features.

    :param features: ``(..., n_actions, L)`` features ``f(s, b)`` of every action
    :param theta: ``(..., L)`` policy parameters (broadcast against ``features``' leading axes)
    :return: ``(..., n_actions)`` ``θ · f(s, b)``
    """
    return (features * theta.unsqueeze(-2)).sum(dim=-1)


def block_indices(x: th.Tensor, n_states: int, n_blocks: int, block_size: int) -> tuple[th.Tensor, th.Tensor]:
    """
    Decode ``[onehot(s), onehot(a_1), ..., onehot(a_m)]`` rows.

    :return: the state indices ``(batch,)`` and the action indices ``(batch, m)``
    """
    states = x[:, :n_states].argmax(dim=1)
    actions = x[:, n_states:].reshape(len(x), n_blocks, block_size).argmax(dim=2)
    return states, actions


def ravel_actions(actions: th.Tensor, n_actions: int) -> th.Tensor:
    """:return: the flat index of ``(..., m)`` actions, the first one most significant (NumPy's C order)"""
    index = th.zeros(actions.shape[:-1], dtype=th.long, device=actions.device)
    for k in range(actions.shape[-1]):
        index = index * n_actions + actions[..., k]
    return index


class FeatureTableRegressor(RewardEstimator):
    """
    A linear regression ``w · φ(s, a_1, ..., a_m)`` on a feature table, for inputs
    ``[onehot(s), onehot(a_1), ..., onehot(a_m)]``: the global ``R(s, a; λ)`` on ``φ(s, a)`` (all agents'
    actions) or the truncated ``R(s, a^i; ζ)`` on ``f(s, a^i)`` (the agent's own).

    :param features: ``(S, A^m, K)`` the features of every state and action tuple
    :param n_actions: actions per block ``A``
    """

    features: th.Tensor

    def __init__(self, features: np.ndarray, n_actions: int):
        nn.Module.__init__(self)
        table = np.asarray(features, dtype=np.float32)
        n_states, n_tuples, _ = table.shape
        self.n_states, self.n_actions = n_states, int(n_actions)
        self.n_blocks = round(np.log(n_tuples) / np.log(n_actions))
        if self.n_actions**self.n_blocks != n_tuples:
            raise ValueError(f"feature table of {n_tuples} action tuples is not a power of n_actions={n_actions}")
        self.input_dim = n_states + self.n_blocks * self.n_actions
        self.register_buffer("features", th.as_tensor(table))
        self.weight = nn.Parameter(th.zeros(table.shape[-1]))

    def forward(self, x: th.Tensor) -> th.Tensor:
        states, actions = block_indices(x, self.n_states, self.n_blocks, self.n_actions)
        return self.features[states, ravel_actions(actions, self.n_actions)] @ self.weight

    def sample_gradient_sq_norm(self, x: th.Tensor) -> th.Tensor:
        states, actions = block_indices(x, self.n_states, self.n_blocks, self.n_actions)
        phi = self.features[states, ravel_actions(actions, self.n_actions)]
        return (phi * phi).sum(-1)
