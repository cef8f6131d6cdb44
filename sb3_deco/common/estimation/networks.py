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

    def sample_gradient_sq_norm(self, x: th.Tensor) -> th.Tensor:
        """
        ``‖∂R(x)/∂w‖²`` per sample, which normalised LMS divides each step by. Only linear models have it in
        closed form (``‖x‖² + 1`` with the bias); an MLP raises.

        :param x: ``(batch, input_dim)`` inputs
        :return: ``(batch,)``
        """
        if len(self.net) != 1:
            raise ValueError("normalised LMS (estimator_step='nlms') needs a linear estimator: net_arch=[] or features")
        return (x * x).sum(-1) + 1.0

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


class AgentPooledEstimator(RewardEstimator):
    """
    ``R(s, a)`` for a team of interchangeable agents whose global state is the concatenation of their
    observations: a shared encoder ``φ(o^j, a^j)`` per agent block, max- and mean-pooled over the agents,
    then a head ``ρ``.

    The pooling makes the estimate invariant to the order of the agents, which suits team rewards such as
    Spread's (each landmark is scored by its closest agent: a max over agents of a per-agent quantity). It
    reads the same input vector ``[s, a]`` as :class:`RewardEstimator`, so consensus treats it alike.

    :param n_agents: number of agent blocks
    :param state_block: size of one agent's block of the state
    :param action_block: size of one agent's block of the joint action
    :param net_arch: hidden sizes of the encoder and of the head
    :param activation_fn: activation function
    """

    def __init__(
        self,
        n_agents: int,
        state_block: int,
        action_block: int,
        net_arch: Sequence[int] = (64, 64),
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        nn.Module.__init__(self)
        self.n_agents, self.state_block, self.action_block = n_agents, state_block, action_block
        self.input_dim = n_agents * (state_block + action_block)
        layers: list[nn.Module] = []
        last = state_block + action_block
        for width in net_arch:
            layers += [nn.Linear(last, width), activation_fn()]
            last = width
        self.encoder = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(2 * last, last), activation_fn(), nn.Linear(last, 1))

    def forward(self, x: th.Tensor) -> th.Tensor:
        n = x.shape[0]
        split = self.n_agents * self.state_block
        states = x[:, :split].reshape(n, self.n_agents, self.state_block)
        actions = x[:, split:].reshape(n, self.n_agents, self.action_block)
        h = self.encoder(th.cat([states, actions], dim=-1))
        return self.head(th.cat([h.max(dim=1).values, h.mean(dim=1)], dim=-1)).squeeze(-1)

    def sample_gradient_sq_norm(self, x: th.Tensor) -> th.Tensor:
        raise ValueError("normalised LMS (estimator_step='nlms') needs a linear estimator, not the pooled one")


#: How each estimator step is taken: plain SGD on the squared error, or normalised LMS.
ESTIMATOR_STEPS = ("sgd", "nlms")
#: ``ε`` of normalised LMS, ``w ← w + α (r − R) ∇R / (ε + ‖∇R‖²)``.
NLMS_EPSILON = 1e-6


def squared_errors(predictions: th.Tensor, targets: th.Tensor, gradient_sq_norm: th.Tensor | None = None) -> th.Tensor:
    """
    Each sample's loss in an estimator's fit, shared by the per-agent, stacked and batched linear fits.

    :param predictions: the estimates
    :param targets: their targets (no gradient flows through them)
    :param gradient_sq_norm: ``‖∂R/∂w‖²`` per sample for normalised LMS (None: plain squared error)
    :return: ``(r − R)²``, divided by ``ε + ‖∂R/∂w‖²`` for normalised LMS
    """
    errors = (targets.detach() - predictions) ** 2
    return errors if gradient_sq_norm is None else errors / (NLMS_EPSILON + gradient_sq_norm)


def fit_regression(
    model: nn.Module,
    optimizer: th.optim.Optimizer,
    inputs: th.Tensor,
    targets: th.Tensor,
    n_samples: int,
    batch_size: int,
    max_grad_norm: float | None = None,
    normalized: bool = False,
) -> float:
    """
    Minibatch MSE regression (lines 7–8 of Alg. 1 and 2, batched over a rollout).

    :param model: the estimator to fit; it starts from its current (consensus) parameters
    :param optimizer: its optimiser (plain SGD by default, so that no moments need mixing)
    :param inputs: ``(n, input_dim)``
    :param targets: ``(n,)``
    :param n_samples: how many samples to draw in all, in shuffled passes over the data (``epochs * n``
        for whole epochs)
    :param batch_size: minibatch size
    :param max_grad_norm: clip each step's gradient to this norm (``None``: plain SGD). It bounds every step, so
        rewards or inputs far larger than the rate was chosen for slow the fit down instead of blowing it up
    :param normalized: normalised LMS: each sample's squared error is divided by ``ε + ‖∂R/∂w‖²``
        (:meth:`RewardEstimator.sample_gradient_sq_norm`), so that the step ``α (r − R) φ / (ε + ‖φ‖²)`` of a
        linear model no longer scales with ``‖φ‖²`` and is stable for every rate in ``(0, 1]``
    :return: the mean squared error over the samples drawn
    """
    n = inputs.shape[0]
    passes = -(-n_samples // n)
    order = th.cat([th.randperm(n) for _ in range(passes)])[:n_samples].to(inputs.device)
    total = 0.0
    for start in range(0, n_samples, batch_size):
        idx = order[start : start + batch_size]
        predictions = model(inputs[idx])
        if normalized:
            with th.no_grad():
                gradient_sq_norm = model.sample_gradient_sq_norm(inputs[idx])  # type: ignore[operator]
            loss = squared_errors(predictions, targets[idx], gradient_sq_norm).mean()
            mse = nn.functional.mse_loss(predictions.detach(), targets[idx]).item()
        else:
            loss = nn.functional.mse_loss(predictions, targets[idx])
            mse = loss.item()
        optimizer.zero_grad()
        loss.backward()
        if max_grad_norm is not None:
            nn.utils.clip_grad_norm_(model.parameters(), max_grad_norm)
        optimizer.step()
        total += mse * len(idx)
    return total / max(n_samples, 1)
