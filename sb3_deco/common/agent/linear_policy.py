"""The linear actor and critics on fixed feature tables (the paper's Sec. 5.1), on the tables and reward models of
:mod:`sb3_deco.common.estimation.linear_features`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution, Distribution
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_deco.common.agent.policies import DecoPolicy
from sb3_deco.common.estimation.linear_features import (
    FeatureTableRegressor,
    feature_logits,
)


class StateFeatureCritic(nn.Module):
    """
    ``ϕ(s) W`` on a one-hot state: ``V(s)`` with one output, ``Q̃(s, ·)`` (features ``ϕ(s) ⊗ onehot(b)``) with
    one output per own action.

    :param state_features: ``(S, D)`` the table ``ϕ``
    :param n_outputs: 1 for V, ``n_actions`` for Q
    """

    features: th.Tensor

    def __init__(self, state_features: np.ndarray, n_outputs: int):
        super().__init__()
        self.register_buffer("features", th.as_tensor(np.asarray(state_features, dtype=np.float32)))
        self.weight = nn.Parameter(th.zeros(np.shape(state_features)[1], n_outputs))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.features[x.argmax(dim=1)] @ self.weight


class JointFeatureCritic(FeatureTableRegressor):
    """
    The joint critic ``Q(s, a) = w · φ(s, a)`` on inputs ``[onehot(s), onehot(a^1), ..., onehot(a^N)]``: the
    canonical layout every agent shares (the counterfactual ``(b, a^{-i})`` is substituted into the input).
    One output column, as the critics' ``(batch, 1)`` convention.

    :param joint_features: ``(S, A^N, K)`` the table ``φ`` (flat joint-action axis, agent 0 most significant)
    :param n_actions: actions per agent
    """

    def forward(self, x: th.Tensor) -> th.Tensor:
        return super().forward(x).unsqueeze(1)


class LinearFeaturePolicy(DecoPolicy):
    """
    A Boltzmann actor ``π(b | s) ∝ exp(θ · f^i(s, b))`` and a linear critic on feature tables, for a
    ``Discrete(S)`` observation that is the state index (the random networked MDP). Use it with plain SGD
    (``optimizer_class=th.optim.SGD``, the default here) to get the paper's linear actor and critic steps.

    The critic follows the algorithm's critic input: the state alone gives ``Q̃(s, ·) = ϕ(s) W`` or
    ``V(s) = ϕ(s) · ν``; the state with the joint action (joint critics) gives ``w · φ(s, a)``.

    :param observation_space: ``Discrete(S)``
    :param action_space: ``Discrete(A)``
    :param lr_schedule: actor learning-rate schedule
    :param policy_features: ``(N, S, A, L)`` every agent's ``f^i(s, b)``; the agent uses row ``agent_index``
    :param state_features: ``(S, D)`` the table ``ϕ(s)``
    :param joint_features: ``(S, A^N, K)`` the table ``φ(s, a)`` (joint critics only)
    :param agent_index: this agent's index ``i``
    :param critic_input_dim: set by the algorithm
    :param critic_output_dim: set by the algorithm
    :param critic_lr_schedule: critic learning-rate schedule
    :param optimizer_class: optimiser (SGD by default)
    :param optimizer_kwargs: its keyword arguments
    """

    actor_features: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        policy_features: np.ndarray | None = None,
        state_features: np.ndarray | None = None,
        joint_features: np.ndarray | None = None,
        agent_index: int = 0,
        critic_input_dim: int = 1,
        critic_output_dim: int = 1,
        critic_lr_schedule: Schedule | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.SGD,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        if not (isinstance(observation_space, spaces.Discrete) and isinstance(action_space, spaces.Discrete)):
            raise ValueError("LinearFeaturePolicy needs a Discrete state-index observation and Discrete actions")
        if policy_features is None or state_features is None:
            raise ValueError("LinearFeaturePolicy needs policy_features (N, S, A, L) and state_features (S, D)")
        self.policy_features = np.asarray(policy_features)
        self.state_features = np.asarray(state_features)
        self.joint_features = None if joint_features is None else np.asarray(joint_features)
        self.agent_index = int(agent_index)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            critic_input_dim=critic_input_dim,
            critic_output_dim=critic_output_dim,
            critic_lr_schedule=critic_lr_schedule,
            net_arch=[],
            ortho_init=False,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs or {},
        )

    def _build_networks(self) -> None:
        table = self.policy_features[self.agent_index]
        n_states, n_actions = table.shape[:2]
        self.register_buffer("actor_features", th.as_tensor(table, dtype=th.float32))
        self.theta = nn.Parameter(th.zeros(table.shape[-1]))
        self.action_dist = CategoricalDistribution(n_actions)
        if self.critic_input_dim == n_states:
            self.critic = StateFeatureCritic(self.state_features, self.critic_output_dim)
        else:
            if self.joint_features is None:
                raise ValueError("a joint critic needs joint_features (S, A^N, K)")
            self.critic = JointFeatureCritic(self.joint_features, n_actions)

    def actor_parameters(self) -> list[nn.Parameter]:
        return [self.theta]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            lr_schedule=self._dummy_schedule,
            policy_features=self.policy_features,
            state_features=self.state_features,
            joint_features=self.joint_features,
            agent_index=self.agent_index,
            critic_input_dim=self.critic_input_dim,
            critic_output_dim=self.critic_output_dim,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )

    def get_distribution(self, obs: PyTorchObs) -> Distribution:
        states = th.as_tensor(obs, device=self.device).long().reshape(-1)
        logits = feature_logits(self.actor_features[states], self.theta)
        return self.action_dist.proba_distribution(action_logits=logits)
