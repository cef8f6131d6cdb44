"""What the actor-critic update reads and calls on a learner, as a typed protocol.

The update's functions (:mod:`~sb3_deco.common.agent.update`, :mod:`~sb3_deco.common.agent.update_loop`,
:mod:`~sb3_deco.common.agent.stacked_update`, and the random streams and divergence check they use) are bound as
methods of :class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm`, which imports them: they cannot import
the class back without a cycle. They take a :class:`Learner` instead, the part of that class they use, and mypy checks
that the class has it wherever one of them is called as a method. Its imports are for the type checker only, so
any module may import it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, Protocol

if TYPE_CHECKING:
    from contextlib import AbstractContextManager

    import numpy as np
    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.type_aliases import Schedule
    from torch import nn

    from sb3_deco.common.agent.buffers import DecoRolloutBuffer
    from sb3_deco.common.agent.policies import DecoPolicy
    from sb3_deco.common.estimation.estimator import Estimator


class Learner(Protocol):
    """
    One agent's learner as the update sees it: its networks and buffer, its update settings, and the hooks that a
    subclass may override (the update calls them as methods, so that an override applies).
    """

    # ------------------------------------------------------------------ the algorithm's flags
    #: ``"q"`` or ``"v"``: the critic's kind
    critic_kind: ClassVar[str]
    #: whether the critic reads the joint action ``Q(s, a)``
    joint_critic: ClassVar[bool]
    #: ``"estimate"``, ``"team"`` or ``"private"``: the reward the critic learns from
    reward_source: ClassVar[str]

    # ------------------------------------------------------------------ spaces, networks and data
    observation_space: spaces.Space
    action_space: spaces.Space
    joint_action_spaces: list[spaces.Space] | None
    agent_index: int
    #: environment steps so far (all copies)
    num_timesteps: int
    device: th.device
    policy: DecoPolicy
    rollout_buffer: DecoRolloutBuffer
    n_steps: int
    n_envs: int
    critic_input: str
    objective: str
    #: the average-reward estimate ``μ``
    mu: float
    #: False where the critic is another agent's (shared critic)
    trains_critic: bool
    #: the team-reward estimator ``R(s, a; λ)`` (None for learners without one)
    estimator: Estimator | None

    # ------------------------------------------------------------------ update settings
    n_epochs: int
    critic_epochs: int
    batch_size: int
    normalize_advantage: bool
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    clip_range_schedule: Schedule | None
    learning_rate: float | Schedule
    lr_schedule: Schedule
    critic_learning_rate: float | Schedule | None
    critic_lr_schedule: Schedule
    _current_progress_remaining: float
    _n_updates: int
    #: its own (torch, numpy) random states, or None (:mod:`~sb3_deco.common.agent.rng`)
    _rng_streams: tuple[th.Tensor, dict[str, Any]] | None

    @property
    def agent_name(self) -> str: ...

    @property
    def logger(self) -> Logger: ...

    @property
    def random_state(self) -> tuple[th.Tensor, dict[str, Any]] | None: ...

    @property
    def _step(self) -> int: ...

    @property
    def _q_takes_action(self) -> bool: ...

    @property
    def joint_compatible_critic(self) -> bool: ...

    @property
    def _own_block(self) -> slice: ...

    @property
    def reward_estimator(self) -> nn.Module: ...

    # ------------------------------------------------------------------ hooks (methods a subclass may override)
    def _tensor(self, array: np.ndarray) -> th.Tensor: ...

    def _estimator_inputs(self) -> th.Tensor: ...

    def encode_own_actions(self, actions: th.Tensor) -> th.Tensor: ...

    def q_values(self, x: th.Tensor, actions: th.Tensor, own: th.Tensor | None = None) -> th.Tensor: ...

    def _critic_batch_input(self, batch: Any) -> th.Tensor: ...

    def _optimized_parameters(self) -> list[th.Tensor]: ...

    def _update_learning_rate(self, optimizers: Any) -> None: ...

    def _record_train(
        self,
        pg_losses: list[float],
        value_losses: list[float],
        entropy_losses: list[float],
        clip_fractions: list[float],
        clip_range: float | None,
    ) -> None: ...

    def random_streams(self) -> AbstractContextManager[None]: ...

    def check_finite(self, module: nn.Module, kind: str, where: str) -> None: ...
