"""Checking a Deco learner's settings and building its networks, rollout buffer and normaliser.

:class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm` keeps its constructor (whose parameters are the
public API) and calls here the checks of the arguments that have a fixed set of values, in the order it always
made them. It binds the other functions as its methods of the same name with a leading underscore
(``setup_model`` is SB3's ``_setup_model``): the learning-rate schedules, the rollout buffer, the policy with its
critic's shape, the reward estimators (:mod:`~sb3_deco.common.estimation.estimator`) and the normaliser. Each function
takes the learner first (``model``, a :class:`~sb3_deco.common.agent.learner.BuildingLearner`, not described again
below).

It is apart because building happens once per learner (or once per load), while the rest of the class runs
every rollout; the values the checks accept are defined here and importable from ``base_algorithm`` as before.
"""

from __future__ import annotations

import inspect
import warnings
from typing import TYPE_CHECKING, Any

from gymnasium import spaces
from stable_baselines3.common.utils import FloatSchedule

from sb3_deco.common.agent.buffers import DecoRolloutBuffer
from sb3_deco.common.agent.load_checks import class_path
from sb3_deco.common.agent.normalization import AgentNormalizer
from sb3_deco.common.estimation.config import restore_estimator_config
from sb3_deco.common.schedules import Warmup
from sb3_deco.common.utils import flat_dim

if TYPE_CHECKING:
    from sb3_deco.common.agent.learner import BuildingLearner

OBJECTIVES = ("discounted", "average")
#: The mixed critics' shared initial value is drawn from the estimator config's ``seed + CRITIC_SEED_OFFSET``.
CRITIC_SEED_OFFSET = 7919
CRITIC_INPUTS = ("state", "obs")
Q_ADVANTAGES = ("auto", "critic", "return", "estimate")


# ------------------------------------------------------------------ the constructor's checks
def deprecated_tensorboard_log(options: dict[str, Any], owner: str) -> str | None:
    """
    :param options: a learner's deprecated keywords; ``tensorboard_log`` is taken out of it
    :param owner: the learner's class name, for the warning
    :return: the folder given (kept as SB3's attribute), or None
    """
    if "tensorboard_log" not in options:
        return None
    warnings.warn(
        f"{owner}: tensorboard_log= is deprecated: a learner writes where its team points it; pass "
        "DecoTeam(..., tensorboard_log=folder)",
        DeprecationWarning,
        stacklevel=3,
    )
    return options.pop("tensorboard_log")


def check_settings(model: BuildingLearner, objective: str, critic_input: str) -> None:
    """
    :param objective: the ``objective`` argument
    :param critic_input: the ``critic_input`` argument
    :raises ValueError: for a value outside its choices, or ``critic_input="obs"`` where the critic must read ``s``
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    if critic_input not in CRITIC_INPUTS:
        raise ValueError(f"critic_input must be one of {CRITIC_INPUTS}, got {critic_input!r}")
    if critic_input == "obs" and (model.joint_critic or "critic" in model.consensus_on or model.shares_critic):
        raise ValueError(
            f"critic_input='obs' cannot work for {type(model).__name__}: its critic is on the joint action, "
            "mixed by consensus or shared, so every agent's critic input must mean the same: the global state"
        )


def check_reward_settings(model: BuildingLearner, q_advantage: str) -> None:
    """
    :param q_advantage: the ``q_advantage`` argument
    :raises ValueError: for a value outside its choices, or ``mu_source="estimate"`` without a critic on ``r̂``
    """
    if model.estimator_config.mu_source == "estimate" and not (
        model.uses_reward_estimator and model.reward_source == "estimate"
    ):
        has = "no reward estimator" if not model.uses_reward_estimator else f"a critic on {model.reward_source} rewards"
        raise ValueError(f"mu_source='estimate' needs a critic trained on R(s, a; λ); {type(model).__name__} has {has}")
    if q_advantage not in Q_ADVANTAGES:
        raise ValueError(f"q_advantage must be one of {Q_ADVANTAGES}, got {q_advantage!r}")
    on_estimate = model.uses_reward_estimator and model.reward_source == "estimate"
    if q_advantage == "estimate" and (model.critic_kind != "q" or model.joint_critic or not on_estimate):
        raise ValueError(
            "q_advantage='estimate' splits Q̃^i(s, a^i) into the reward estimate of the step and a critic of what "
            f"follows: it needs a truncated Q critic trained on R(s, a; λ), which {type(model).__name__} has not"
        )


def check_spaces(model: BuildingLearner) -> None:
    """
    :raises ValueError: for an action space the algorithm does not support, or advantages normalised over one sample
    """
    if not isinstance(model.action_space, model.supported_action_spaces_):
        raise ValueError(
            f"{type(model).__name__} does not support the action space {model.action_space}; "
            f"supported: {[s.__name__ for s in model.supported_action_spaces_]}"
        )
    if model.n_steps * model.n_envs < 2 and model.normalize_advantage:
        raise ValueError("normalize_advantage=True needs n_steps * n_envs > 1; pass normalize_advantage=False")


# ------------------------------------------------------------------ building (SB3's _setup_model)
def critic_input_dim(model: BuildingLearner) -> int:
    """
    :return: the critic's input size: ``s`` (or the flat observation), the own action where the critic reads it,
        or ``[s, a]`` for joint critics
    """
    if model.joint_critic:
        # One canonical layout for every agent: [s, a^1, ..., a^N] in agent order (docs/algorithms.md).
        return model.state_dim + model.joint_action_dim
    base = flat_dim(model.observation_space) if model.critic_input == "obs" else model.state_dim
    return base + (flat_dim(model.action_space) if model._q_takes_action else 0)


def critic_output_dim(model: BuildingLearner) -> int:
    """
    :return: the critic's output size: one per own action for a truncated Q critic on Discrete actions, else 1
    """
    if model.critic_kind == "q" and isinstance(model.action_space, spaces.Discrete) and not model.joint_critic:
        return int(model.action_space.n)
    return 1


def setup_model(model: BuildingLearner) -> None:
    """
    SB3's ``_setup_model``: the schedules, the seeds, the rollout buffer, the policy and its optimiser, the reward
    estimators and the normaliser.
    """
    # After a load, the config is the saved one (or, in an older file, made of the flat options saved).
    model.estimator_config = restore_estimator_config(model.__dict__)
    warmup = model.__dict__.pop("actor_warmup_steps", 0)  # a file saved before the warm-up became a schedule
    if warmup:
        # Such a file's rate is a constant or a StepDecay (Warmup refuses any other schedule, by name).
        model.learning_rate = Warmup(model.learning_rate, warmup)  # type: ignore[arg-type]
    model._setup_lr_schedule()
    model.critic_lr_schedule = FloatSchedule(
        model.learning_rate if model.critic_learning_rate is None else model.critic_learning_rate
    )
    model.set_random_seed(model.seed)
    model.rollout_buffer_class = DecoRolloutBuffer
    # Saved as plain text, so that a safe load (which unpickles nothing) can find the policy class by name.
    model.policy_class_path = f"{model.policy_class.__module__}:{model.policy_class.__qualname__}"
    # Also as text: load names the class a file was saved by (load_checks.check_saved_class).
    model.algorithm_class_path = class_path(type(model))
    model.rollout_buffer = DecoRolloutBuffer(
        model.n_steps,
        model.observation_space,
        model.action_space,
        device=model.device,
        gamma=model._gae_gamma,
        gae_lambda=model.gae_lambda,
        n_envs=model.n_envs,
        state_dim=model.state_dim,
        joint_action_dim=model.joint_action_dim,
    )
    policy_kwargs = dict(model.policy_kwargs)
    policy_params = inspect.signature(model.policy_class).parameters
    if "agent_index" in policy_params:
        # Policies with per-agent tables (LinearFeaturePolicy) pick their own row.
        policy_kwargs.setdefault("agent_index", model.agent_index)
    if "critic_action_dim" in policy_params and model._q_takes_action and not model.joint_critic:
        policy_kwargs["critic_action_dim"] = flat_dim(model.action_space)
    elif model.joint_critic and policy_kwargs.get("critic_architecture") == "compatible":
        # The joint compatible critic reads every agent's standardised action where the others read the joint one.
        policy_kwargs["critic_action_dim"] = model.joint_action_dim
    if "critic" in model.consensus_on and "critic_seed" in policy_params:
        assert model.estimator_config.seed is not None  # the constructor, or the team, gives it one
        # Critics that consensus averages start equal (one shared seed), as the estimators do.
        policy_kwargs.setdefault("critic_seed", model.estimator_config.seed + CRITIC_SEED_OFFSET)
    model.policy = model.policy_class(  # type: ignore[assignment]
        model.observation_space,
        model.action_space,
        model.lr_schedule,
        critic_input_dim=model._critic_input_dim(),
        critic_output_dim=model._critic_output_dim(),
        critic_lr_schedule=model.critic_lr_schedule,
        **policy_kwargs,
    ).to(model.device)
    model.clip_range_schedule = None if model.clip_range is None else FloatSchedule(model.clip_range)
    model._setup_estimators()
    if model.normalize is not None and model.normalizer is None:
        model.normalizer = AgentNormalizer(model.observation_space, model.state_dim, model.gamma, model.normalize)
