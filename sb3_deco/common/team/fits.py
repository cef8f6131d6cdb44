"""The local fits of a team's reward estimators, for all alike agents at once.

Each agent fits its own ``R(s, a; λ^i)`` to its own reward at the end of every rollout (lines 7–8 of Alg. 1 and
2), and V-Deco its truncated ``R(s, a^i; ζ^i)`` to ``r̂^i`` (line 8 of Alg. 2): a few dozen small SGD steps per
agent and estimator. Where the agents' estimators are alike MLPs (or alike agent-pooled estimators) with alike
optimisers, :func:`local_updates` stacks their parameters along a leading agent dimension, as
:mod:`~sb3_deco.common.agent.stacked_update` does for the actor-critic update, and runs one batched step per minibatch
for all of them: one batched product per layer, one backward pass of the summed losses, each agent's own gradient
clip and one optimiser step over the stacked tensors.

Each agent still draws its own sample order from the global stream, agent after agent, as its own fit draws it,
and fits its own data (its replay of its own rewards). The result equals the per-agent fits to float32 rounding
(the batched product may take other BLAS kernels than ``F.linear``), not bit for bit.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.stacked_update import (
    ELEMENTWISE_OPTIMIZERS,
    _is_mlp,
    _optimizer_options,
    _scalar_states_equal,
    _StackedParameters,
)
from sb3_deco.common.estimation.estimator import Estimator
from sb3_deco.common.estimation.networks import AgentPooledEstimator, RewardEstimator, squared_errors

#: Settings of the fit that must be equal across the estimators.
FIT_SETTINGS = ("batch_size", "max_grad_norm", "step")


def fit_obstacle(models: list[DecoOnPolicyAlgorithm]) -> str | None:
    """
    :param models: a team's learners
    :return: why their team-reward estimators' local fits cannot be stacked (None if they may be, given alike data
        at fit time)
    """
    if len(models) < 2:
        return "a single learner"
    if not all(m.uses_reward_estimator for m in models):
        return "learners without a reward estimator"
    for model in models:
        if type(model).local_update is not DecoOnPolicyAlgorithm.local_update:
            return f"{type(model).__name__} has its own local_update()"
    return _learner_obstacle(models) or stack_obstacle(_estimators(models))


def truncated_fit_obstacle(models: list[DecoOnPolicyAlgorithm]) -> str | None:
    """
    :param models: a team's learners
    :return: why V-Deco's fits of the truncated ``R(s, a^i; ζ)`` cannot be stacked (None if they may be)
    """
    if len(models) < 2:
        return "a single learner"
    for model in models:
        if getattr(model, "truncated", None) is None:
            return "learners without a truncated reward estimator"
        if not _rollout_end_in_steps(model):
            return f"{type(model).__name__} has its own finish_rollout()"
    vdecos: list[Any] = models  # V-Deco's, whose ζ the base class does not declare
    return _learner_obstacle(models) or stack_obstacle([m.truncated for m in vdecos])


def _rollout_end_in_steps(model: DecoOnPolicyAlgorithm) -> bool:
    """:return: whether ``model``'s ``finish_rollout`` is the one of the class that splits it into
    ``truncated_fit_data``, the fit, ``record_truncated_fit`` and ``finish_rollout_with`` (V-Deco's)"""
    owner = next((c for c in type(model).__mro__ if "truncated_fit_data" in vars(c)), None)
    return owner is not None and type(model).finish_rollout is vars(owner).get("finish_rollout")


def _estimators(models: list[DecoOnPolicyAlgorithm]) -> list[Estimator]:
    """:return: the learners' team-reward estimators (every learner has one)"""
    estimators = [m.estimator for m in models]
    assert all(e is not None for e in estimators)
    return estimators  # type: ignore[return-value]


def _learner_obstacle(models: list[DecoOnPolicyAlgorithm]) -> str | None:
    if any(model.random_state is not None for model in models):
        return "each agent draws from its own random streams"
    return None


def stack_obstacle(estimators: list[Estimator]) -> str | None:
    """
    :param estimators: alike agents' :class:`~sb3_deco.common.estimation.estimator.Estimator` objects
    :return: why their fits cannot run as one stacked fit (None if they may, given alike data at fit time)
    """
    first = estimators[0]
    shapes = [p.shape for p in first.network.parameters()]
    for estimator in estimators:
        network, optimizer = estimator.network, estimator.optimizer
        networks = _networks(network)
        if networks is None or not all(_is_mlp(part) for part in networks):
            return f"the {type(network).__name__} estimator (stacked fits need MLPs)"
        if [p.shape for p in network.parameters()] != shapes or _layout(network) != _layout(first.network):
            return "estimators of different shapes"
        if type(optimizer) is not type(first.optimizer) or not isinstance(optimizer, ELEMENTWISE_OPTIMIZERS):
            return f"the estimator optimiser {type(optimizer).__name__} (stacked fits need an elementwise one)"
        for name in FIT_SETTINGS:
            if getattr(estimator.config, name) != getattr(first.config, name):
                return f"different estimator {name}"
        if estimator.device != first.device:
            return "different device"
    return None


def _networks(estimator: nn.Module) -> list[nn.Module] | None:
    """:return: the estimator's networks that the stacked forward pass runs; None for a class it does not cover"""
    if type(estimator) is AgentPooledEstimator:
        return [estimator.encoder, estimator.head]
    if type(estimator) is RewardEstimator:
        return [estimator.net]
    return None


def _layout(estimator: nn.Module) -> tuple[int, ...]:
    """:return: how the pooled estimator splits its input into agent blocks (empty for a plain MLP)"""
    if isinstance(estimator, AgentPooledEstimator):
        return (estimator.n_agents, estimator.state_block, estimator.action_block)
    return ()


def _stacked_forward(stack: _StackedParameters, estimator: RewardEstimator, x: th.Tensor) -> th.Tensor:
    """
    :param estimator: agent 0's estimator, whose structure every agent shares
    :param x: ``(N, B, input_dim)`` each agent's inputs
    :return: ``(N, B)`` each agent's estimate, as its own ``forward`` computes it with batched products
    """
    if not isinstance(estimator, AgentPooledEstimator):
        return stack.mlp(estimator.net, x).squeeze(-1)
    n_models, size = x.shape[:2]
    n, split = estimator.n_agents, estimator.n_agents * estimator.state_block
    states = x[..., :split].reshape(n_models, size, n, estimator.state_block)
    actions = x[..., split:].reshape(n_models, size, n, estimator.action_block)
    blocks = th.cat([states, actions], dim=-1).reshape(n_models, size * n, -1)
    h = stack.mlp(estimator.encoder, blocks).reshape(n_models, size, n, -1)
    # amax, twice as fast as max with its backward here, has max's values; its gradient differs only where blocks
    # tie for the maximum (split evenly, not all to one), which past a ReLU happens where the gradient is zero.
    return stack.mlp(estimator.head, th.cat([h.amax(dim=2), h.mean(dim=2)], dim=-1)).squeeze(-1)


def _data_obstacle(optimizers: list[th.optim.Optimizer], fits: list[tuple[th.Tensor, th.Tensor, int]]) -> str | None:
    """:return: why this fit cannot be stacked, once the data and learning rates are set (None if it can)"""
    first, reference = optimizers[0], fits[0]
    for optimizer, (inputs, targets, share) in zip(optimizers, fits, strict=True):
        if inputs.shape != reference[0].shape or targets.shape != reference[1].shape or share != reference[2]:
            return "fits of different sizes"
        if _optimizer_options(optimizer) != _optimizer_options(first) or not _scalar_states_equal(optimizer, first):
            return "different estimator optimiser settings or states"
    return None


def local_updates(models: list[DecoOnPolicyAlgorithm], block: int, n_blocks: int, stack: bool = True) -> None:
    """
    Every agent's :meth:`~DecoOnPolicyAlgorithm.local_update` for one block of the rollout: stacked where the agents
    qualify, else agent by agent.

    :param models: the team's learners, in agent order
    :param block: index of this block in the rollout
    :param n_blocks: number of blocks
    :param stack: whether stacking is allowed at all (the team's ``stack_agents``)
    """
    if not stack or fit_obstacle(models) is not None:
        for model in models:
            with model.random_streams():
                model.local_update(block, n_blocks)
        return
    # The μ steps and replay writes draw no random numbers, so running them first leaves every agent's draws as
    # they were.
    data = []
    for model in models:
        fit = model._local_fit_data(block, n_blocks)
        assert fit is not None  # every learner here has an estimator (fit_obstacle)
        data.append(fit)
    losses = fit_stacked(_estimators(models), data)
    for model, loss in zip(models, losses, strict=True):
        model._record_local_fit(loss)


def finish_rollouts(models: list[DecoOnPolicyAlgorithm], stack: bool = True) -> None:
    """
    Every agent's :meth:`~DecoOnPolicyAlgorithm.finish_rollout`, with V-Deco's fits of ``ζ`` stacked where the agents
    qualify.

    :param models: the team's learners, in agent order
    :param stack: whether stacking is allowed at all (the team's ``stack_agents``)
    """
    if not stack or truncated_fit_obstacle(models) is not None:
        for model in models:
            with model.random_streams():
                model.finish_rollout()
        return
    # Each agent's rollout end draws random numbers only in the fit of ζ, so the fits can run together.
    vdecos: list[Any] = models  # V-Deco's steps (truncated_fit_obstacle), which the base class does not declare
    r_hats = [model._training_rewards() for model in vdecos]
    data = []
    for model, r_hat in zip(vdecos, r_hats, strict=True):
        fit = model.truncated_fit_data(r_hat)
        assert fit is not None  # every learner here fits ζ (truncated_fit_obstacle)
        data.append(fit)
    losses = fit_stacked([m.truncated for m in vdecos], data)
    for model, loss, r_hat in zip(vdecos, losses, r_hats, strict=True):
        model.record_truncated_fit(loss)
        model.finish_rollout_with(r_hat)


def fit_stacked(estimators: list[Estimator], data: list[tuple[th.Tensor, th.Tensor, int]]) -> list[float]:
    """
    Every estimator's :meth:`~sb3_deco.common.estimation.estimator.Estimator.fit` on its own data, as one stacked fit
    where the data allow (:func:`stack_obstacle` must hold already), else one after the other.

    :param estimators: alike agents' estimators, in agent order
    :param data: each one's inputs, targets and number of samples to draw
    :return: each one's mean squared error over its samples drawn
    """
    optimizers = [e.optimizer for e in estimators]
    if _data_obstacle(optimizers, data) is None:
        inputs, targets = [x for x, _, _ in data], [y for _, y, _ in data]
        networks = [e.network for e in estimators]
        return fit_regression_stacked(networks, optimizers, inputs, targets, data[0][2], *estimators[0].fit_settings)
    return [e.fit(*fit) for e, fit in zip(estimators, data, strict=True)]


def fit_regression_stacked(
    estimators: list[RewardEstimator],
    optimizers: list[th.optim.Optimizer],
    inputs: list[th.Tensor],
    targets: list[th.Tensor],
    n_samples: int,
    batch_size: int,
    max_grad_norm: float | None = None,
    normalized: bool = False,
) -> list[float]:
    """
    :func:`~sb3_deco.common.estimation.networks.fit_regression` of every agent's estimator on its own data, as one
    stacked fit. The estimators are alike MLPs or alike agent-pooled estimators (:func:`fit_obstacle`), the data of
    equal sizes.

    :param estimators: each agent's estimator
    :param optimizers: their optimisers
    :param inputs: each agent's ``(n, input_dim)`` inputs
    :param targets: each agent's ``(n,)`` targets
    :param n_samples: samples drawn per agent
    :param batch_size: minibatch size
    :param max_grad_norm: each agent's gradient-norm clip (``None``: none)
    :param normalized: normalised LMS steps
    :return: each agent's mean squared error over its samples drawn
    """
    n, device = inputs[0].shape[0], inputs[0].device
    passes = -(-n_samples // n)
    # Agent after agent, as each agent's own fit draws its order.
    order = th.stack([th.cat([th.randperm(n) for _ in range(passes)])[:n_samples] for _ in estimators]).to(device)
    stack = _StackedParameters(optimizers)
    total = th.zeros(len(estimators), dtype=th.float64, device=device)
    for start in range(0, n_samples, batch_size):
        idx = order[:, start : start + batch_size]
        x = th.stack([agent_inputs[rows] for agent_inputs, rows in zip(inputs, idx, strict=True)])
        y = th.stack([agent_targets[rows] for agent_targets, rows in zip(targets, idx, strict=True)])
        predictions = _stacked_forward(stack, estimators[0], x)
        squared = squared_errors(predictions, y)
        if normalized:
            with th.no_grad():
                gradient_sq_norm = estimators[0].sample_gradient_sq_norm(x)
            loss = squared_errors(predictions, y, gradient_sq_norm).mean(dim=1)
            mse = squared.detach().mean(dim=1)
        else:
            loss = squared.mean(dim=1)
            mse = loss.detach()
        stack.optimizer.zero_grad()
        loss.sum().backward()
        if max_grad_norm is not None:
            stack.clip_gradients(max_grad_norm)
        stack.optimizer.step()
        total += mse.double() * idx.shape[1]
    stack.write_back()
    return (total / max(n_samples, 1)).tolist()
