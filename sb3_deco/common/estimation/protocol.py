"""What the reward estimator's hooks read and set on a learner, as typed protocols.

The hooks of :mod:`~sb3_deco.common.estimation.estimator` (the functions after its ``Estimator`` class) are bound as
methods of :class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm`, in the agent folder, which this
folder may not import (the core folders import only downwards: team, agent, estimation, consensus, vec_env). They
take an :class:`EstimatingLearner` instead: the part of a learner they use, its rollout buffer, normaliser and
policy typed by the little they use of each (:class:`RolloutFields`, :class:`RewardScaler`, :class:`CriticOwner`).
The agent's :class:`~sb3_deco.common.agent.learner.Learner` extends it, and mypy checks that the class has it
wherever a hook is called as one of its methods. Its imports are for the type checker only, so any module may
import it.

What a hook only reads is a read-only property here, so that the learner may hold a narrower type (its own
rollout buffer, its policy); what a hook sets (``estimator``, ``mu``, ``estimator_config``) is a plain attribute.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, TypeVar

if TYPE_CHECKING:
    import numpy as np
    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.logger import Logger
    from torch import nn

    from sb3_deco.common.estimation.config import EstimatorConfig

#: The learner's estimator class: :class:`~sb3_deco.common.estimation.estimator.Estimator` (the hooks take an
#: ``EstimatingLearner[Estimator]``). A parameter, not an import, because that module imports this one: the layout
#: test refuses import cycles, those of type checking included.
EstimatorT = TypeVar("EstimatorT")


class RolloutFields(Protocol):
    """A rollout buffer as the estimator's hooks read it: its fields, flat over the steps and env copies."""

    def flat(self, name: str) -> np.ndarray:
        """
        :param name: a ``(n_steps, n_envs, ...)`` field (``"states"``, ``"joint_actions"``, ``"private_rewards"``,
            ``"team_rewards"``)
        :return: ``(n_steps * n_envs, ...)`` in step-major order
        """


class RewardScaler(Protocol):
    """A learner's normaliser as :func:`~sb3_deco.common.estimation.estimator.predict_team_reward` reads it."""

    @property
    def ret_rms(self) -> object | None:
        """The running statistics of the rewards, or None where the rewards are not normalised."""

    @property
    def reward_scale(self) -> float:
        """The scale that training rewards are divided by."""


class CriticOwner(Protocol):
    """A learner's policy as the consensus vector reads it: the critic whose weights consensus may mix."""

    @property
    def critic(self) -> nn.Module: ...


class EstimatingLearner(Protocol[EstimatorT]):
    """
    One learner as the estimator's hooks see it: its estimator and its settings, the rollout, ``μ``, and the
    hooks they call as methods (so that a subclass's override applies).
    """

    # ------------------------------------------------------------------ the algorithm's flags
    # Class attributes of the learner, typed here as read-only properties: a subclass that sets one without an
    # annotation (``consensus_on = ("critic",)``) has the narrower type mypy infers, which a property accepts.
    @property
    def uses_reward_estimator(self) -> bool:
        """Whether the learner fits the team-reward estimator ``R(s, a; λ)``."""

    @property
    def reward_source(self) -> str:
        """``"estimate"``, ``"team"`` or ``"private"``: the reward the critic learns from."""

    @property
    def consensus_on(self) -> tuple[str, ...]:
        """What the consensus vector holds, in order: ``"estimator"``, ``"mu"``, ``"critic"``."""

    @property
    def estimator_class(self) -> type[EstimatorT]:
        """The class of the learner's estimators."""

    # ------------------------------------------------------------------ set by the hooks
    #: the team-reward estimator (None for a learner without one)
    estimator: EstimatorT | None
    #: the reward estimators' settings
    estimator_config: EstimatorConfig
    #: the average-reward estimate ``μ``
    mu: float

    # ------------------------------------------------------------------ read by the hooks
    @property
    def joint_action_spaces(self) -> list[spaces.Space] | None: ...

    @property
    def state_dim(self) -> int: ...

    @property
    def agent_index(self) -> int: ...

    @property
    def device(self) -> th.device: ...

    @property
    def rollout_buffer(self) -> RolloutFields: ...

    @property
    def normalizer(self) -> RewardScaler | None: ...

    @property
    def policy(self) -> CriticOwner: ...

    @property
    def logger(self) -> Logger: ...

    @property
    def reward_estimator(self) -> nn.Module: ...

    @property
    def _step(self) -> int: ...

    # ------------------------------------------------------------------ hooks (methods a subclass may override)
    def uses_consensus(self) -> bool: ...

    def model_states(self, states: np.ndarray) -> np.ndarray: ...

    def _tensor(self, array: np.ndarray) -> th.Tensor: ...

    def _estimator_inputs(self) -> th.Tensor: ...

    def _estimate_team_reward(self, states: np.ndarray, joint_actions: np.ndarray) -> np.ndarray: ...

    def _local_fit_data(self, block: int, n_blocks: int) -> tuple[th.Tensor, th.Tensor, int] | None: ...

    def _record_local_fit(self, loss: float) -> None: ...

    def _consensus_parts(self) -> list[th.Tensor]: ...

    def check_finite(self, module: nn.Module, kind: str, where: str) -> None: ...
