"""What the learner's functions outside its class read and call on it, as typed protocols.

:class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm` binds functions of other modules as its
methods: the update's (:mod:`~sb3_deco.common.agent.update`, :mod:`~sb3_deco.common.agent.update_loop`,
:mod:`~sb3_deco.common.agent.stacked_update`, and the random streams and divergence check they use), the settings'
checks and building (:mod:`~sb3_deco.common.agent.setup`) and the reward estimator's hooks
(:mod:`~sb3_deco.common.estimation.estimator`). It imports them, so they cannot import the class back without a
cycle. They take a protocol instead, the part of that class they use, and mypy checks that the class has it
wherever one of them is called as a method:

- :class:`Learner`, for the update: it extends the estimator's
  :class:`~sb3_deco.common.estimation.protocol.EstimatingLearner` (the estimation folder may not import this one,
  so its protocol is defined there and this one is compatible with it by extending it);
- :class:`BuildingLearner`, for the checks and ``_setup_model``: a :class:`Learner` with what building reads and
  sets besides.

At run time they import only the estimation folder's protocol and ``Estimator`` class (a generic base needs
its argument), which import nothing of this folder; the rest is for the type checker.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from sb3_deco.common.estimation.estimator import Estimator
from sb3_deco.common.estimation.protocol import EstimatingLearner

if TYPE_CHECKING:
    from contextlib import AbstractContextManager

    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.type_aliases import Schedule

    from sb3_deco.common.agent.buffers import DecoRolloutBuffer
    from sb3_deco.common.agent.normalization import AgentNormalizer
    from sb3_deco.common.agent.policies import DecoPolicy


class Learner(EstimatingLearner[Estimator], Protocol):
    """
    One agent's learner as the update sees it: its networks and buffer, its update settings, and the hooks that a
    subclass may override (the update calls them as methods, so that an override applies). What the estimator's
    hooks use too (``μ``, the device, the logger, ``check_finite``, ...) is declared by the protocol it extends.
    """

    # ------------------------------------------------------------------ the algorithm's flags
    #: ``"q"`` or ``"v"``: the critic's kind
    critic_kind: ClassVar[str]
    #: whether the critic reads the joint action ``Q(s, a)``
    joint_critic: ClassVar[bool]

    # ------------------------------------------------------------------ spaces, networks and data
    observation_space: spaces.Space
    action_space: spaces.Space
    #: environment steps so far (all copies)
    num_timesteps: int
    policy: DecoPolicy
    rollout_buffer: DecoRolloutBuffer
    n_steps: int
    n_envs: int
    critic_input: str
    objective: str
    #: False where the critic is another agent's (shared critic)
    trains_critic: bool

    # ------------------------------------------------------------------ update settings
    n_epochs: int
    critic_epochs: int
    batch_size: int
    normalize_advantage: bool
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    #: SB3's KL early stop: an agent stops its update past ``1.5 * target_kl``; None: never
    target_kl: float | None
    verbose: int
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
    def random_state(self) -> tuple[th.Tensor, dict[str, Any]] | None: ...

    @property
    def _q_takes_action(self) -> bool: ...

    @property
    def joint_compatible_critic(self) -> bool: ...

    @property
    def _own_block(self) -> slice: ...

    # ------------------------------------------------------------------ hooks (methods a subclass may override)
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
        approx_kl: list[float],
        n_epochs: int,
    ) -> None: ...

    def random_streams(self) -> AbstractContextManager[None]: ...


class BuildingLearner(Learner, Protocol):
    """
    One agent's learner as its settings' checks and ``_setup_model`` see it (:mod:`~sb3_deco.common.agent.setup`):
    a :class:`Learner`, with the capability flags, the constructor's settings and what building sets.
    """

    # ------------------------------------------------------------------ the algorithm's flags
    shares_critic: ClassVar[bool]

    @property
    def supported_action_spaces_(self) -> tuple[type[spaces.Space], ...]:
        """A class attribute; read-only here, so that a subclass's unannotated tuple (a narrower type) fits."""

    # ------------------------------------------------------------------ the constructor's settings
    seed: int | None
    gamma: float
    gae_lambda: float
    clip_range: float | Schedule | None
    policy_kwargs: dict[str, Any]
    normalize: dict[str, Any] | None

    # ------------------------------------------------------------------ set by building
    rollout_buffer_class: type[RolloutBuffer] | None
    policy_class_path: str
    algorithm_class_path: str
    normalizer: AgentNormalizer | None

    @property
    def policy_class(self) -> type[BasePolicy]: ...

    @property
    def joint_action_dim(self) -> int: ...

    @property
    def _gae_gamma(self) -> float: ...

    # ------------------------------------------------------------------ methods building calls
    def set_random_seed(self, seed: int | None = None) -> None: ...

    def _setup_lr_schedule(self) -> None: ...

    def _setup_estimators(self) -> None: ...

    def _critic_input_dim(self) -> int: ...

    def _critic_output_dim(self) -> int: ...
