"""Parameterised reward models: the global ``R(s, a; λ)`` and the truncated ``R(s, a^i; ζ)``.

Sec. 4.2 of the paper: each agent keeps its own ``λ^i``; consensus keeps them close, so every
agent's ``R(s, a; λ^i)`` estimates the team reward ``r̄ = mean_j r^j`` without any reward crossing
an edge. The V-variant also fits ``R(s, a^i; ζ^i)`` on the agent's own action (Eq. 8).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn


class RewardEstimator(nn.Module):
    """
    A scalar regression model on a flat input vector: an MLP, or linear when ``net_arch`` is empty.

    :param input_dim: size of the input vector (e.g. global state plus one-hot joint action)
    :param net_arch: hidden layer sizes; ``[]`` gives a linear model on the input
    :param activation_fn: activation between hidden layers
    """

    def __init__(self, input_dim: int, net_arch: Sequence[int] = (64, 64), activation_fn: type[nn.Module] = nn.ReLU):
        super().__init__()
        layers: list[nn.Module] = []
        last = input_dim
        for width in net_arch:
            layers += [nn.Linear(last, width), activation_fn()]
            last = width
        layers.append(nn.Linear(last, 1))
        self.net = nn.Sequential(*layers)
        self.input_dim = input_dim

    def forward(self, x: th.Tensor) -> th.Tensor:
        """
        :param x: ``(batch, input_dim)`` inputs
        :return: ``(batch,)`` predicted rewards
        """
        return self.net(x).squeeze(-1)

    def parameters_vector(self) -> th.Tensor:
        """:return: all parameters as one detached 1-D tensor (what consensus mixes)"""
        return nn.utils.parameters_to_vector(self.parameters()).detach().clone()

    def load_parameters_vector(self, vector: th.Tensor) -> None:
        """
        Overwrite the parameters in place from a 1-D tensor.

        :param vector: the new parameters, in :meth:`parameters_vector` order
        """
        with th.no_grad():
            nn.utils.vector_to_parameters(vector.to(next(self.parameters()).device), self.parameters())


def fit_regression(
    model: nn.Module,
    optimizer: th.optim.Optimizer,
    inputs: th.Tensor,
    targets: th.Tensor,
    epochs: int,
    batch_size: int,
    generator: th.Generator | None = None,
) -> float:
    """
    A few epochs of minibatch MSE regression (lines 7–8 of Alg. 1 and 2, batched over a rollout).

    :param model: the estimator to fit; it starts from its current (consensus) parameters
    :param optimizer: its optimiser (plain SGD by default, so that no moments need mixing)
    :param inputs: ``(n, input_dim)``
    :param targets: ``(n,)``
    :param epochs: passes over the data
    :param batch_size: minibatch size
    :param generator: random stream for the minibatch order
    :return: the mean squared error of the last epoch
    """
    n = inputs.shape[0]
    last = 0.0
    for _ in range(epochs):
        perm = th.randperm(n, generator=generator, device="cpu").to(inputs.device)
        total = 0.0
        for start in range(0, n, batch_size):
            idx = perm[start : start + batch_size]
            loss = nn.functional.mse_loss(model(inputs[idx]), targets[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(idx)
        last = total / n
    return last
