"""The actor-critic side of a Deco learner: the critic's inputs and targets at the rollout's end, and its update.

- the rewards the critic learns from (``r̂ = R(s, a; λ^i)``, or the true team or private reward of the
  baselines), the average-reward shift ``r − μ`` and SB3's GAE / TD(λ) on them (docs/algorithms.md, steps 4–5);
- the critic's inputs, the encoding of the own action in them and ``Q(x, a^i)``;
- step 6, the policy-gradient and critic update: the learning rates, one agent's minibatches
  (:class:`AgentMinibatches`) for the loop of :mod:`~sb3_deco.common.agent.update_loop`, and SB3's ``train/`` records.

Each function takes the learner first (``model``, a :class:`~sb3_deco.common.agent.learner.Learner`, not described again
below) and is bound in
:class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm` as the method of the same name, with a leading
underscore for the private ones (``gae`` is ``_gae``; ``update_learning_rate`` is SB3's
``_update_learning_rate``); the functions call each other through those methods, so that a subclass's override
still applies. The algorithms' own ``finish_rollout`` (Q-Deco, V-Deco) builds on these pieces.

It is apart from the reward estimator (:mod:`~sb3_deco.common.estimation.estimator`) because the two meet only through
``r̂``; the stacked team update (:mod:`~sb3_deco.common.agent.stacked_update`) forms the same minibatches for alike
agents at once.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import explained_variance

from sb3_deco.common.agent.update_loop import ForwardPass
from sb3_deco.common.schedules import StepDecay
from sb3_deco.common.utils import encode_policy_actions, flat_dim, flatten_batch

if TYPE_CHECKING:
    from sb3_deco.common.agent.learner import Learner


# ------------------------------------------------------------------ rollout-end targets (steps 4–5)
def training_rewards(model: Learner) -> np.ndarray:
    """
    :return: ``(n_steps, n_envs)`` the reward the critic learns from (``r̂^i = R(s, a; λ^i)`` for Deco)
    """
    buf = model.rollout_buffer
    if model.reward_source == "team":
        return buf.team_rewards.copy()
    if model.reward_source == "private":
        return buf.private_rewards.copy()
    assert model.estimator is not None  # every learner whose critic learns from r̂ has one
    r_hat = model.estimator.team_estimate(buf.flat("states"), buf.flat("joint_actions"), model.mu)
    return r_hat.reshape(model.n_steps, model.n_envs)


def critic_x(model: Learner, states: np.ndarray, obs: np.ndarray, joint_actions: np.ndarray | None = None) -> th.Tensor:
    """
    :param states: ``(n, state_dim)`` global states
    :param obs: ``(n, ...)`` the agent's observations
    :param joint_actions: ``(n, joint_action_dim)`` joint actions (joint critics only)
    :return: the critic's input without the own action: ``s``, the flat observation, or ``[s, a]``
    """
    if model.joint_critic:
        assert joint_actions is not None
        return model._tensor(np.concatenate([states, joint_actions], axis=1))
    if model.critic_input == "obs":
        return model._tensor(flatten_batch(model.observation_space, obs))
    return model._tensor(states)


def gae(
    model: Learner, rewards: np.ndarray, values: np.ndarray, last_values: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """
    SB3's GAE / TD(λ) on the given rewards (which already hold the truncation bootstrap), in the rollout buffer.

    :param rewards: ``(n_steps, n_envs)`` rewards
    :param values: ``(n_steps, n_envs)`` the critic's values on the rollout
    :param last_values: ``(n_envs,)`` its values after the last step
    :return: ``(advantages, returns)``, both ``(n_steps, n_envs)``
    """
    buf = model.rollout_buffer
    assert buf.last_dones is not None
    buf.rewards = rewards.astype(np.float32)
    buf.values = values.astype(np.float32)
    buf.compute_returns_and_advantage(th.as_tensor(last_values), buf.last_dones)
    return buf.advantages.copy(), buf.returns.copy()


def shift_reward(model: Learner, rewards: np.ndarray) -> np.ndarray:
    """
    :param rewards: rewards
    :return: ``r − μ`` for the average-reward objective, else the rewards unchanged
    """
    return rewards - model.mu if model.objective == "average" else rewards


# ------------------------------------------------------------------ the critic and the own action
def encode_own_actions(model: Learner, actions: th.Tensor) -> th.Tensor:
    """
    :param actions: ``(n, ...)`` policy-space own actions
    :return: ``(n, flat_dim)`` their encoding in the joint action and in critic inputs: the executed action for
        Box (squashed or clipped), one-hot for Discrete and MultiDiscrete factors, 0/1 for MultiBinary
    """
    if isinstance(model.action_space, spaces.Box):
        return model.policy.env_action(actions.float()).reshape(len(actions), -1)
    return encode_policy_actions(model.action_space, actions)


def executed_actions(model: Learner, actions: np.ndarray) -> np.ndarray:
    """
    :param actions: ``(n, ...)`` policy-space actions, as :meth:`act` returns and the buffer stores them
    :return: the actions as the env executes them (Box: squashed or clipped to the bounds; Discrete: shifted by
        the space's ``start``)
    """
    if isinstance(model.action_space, (spaces.Discrete, spaces.MultiDiscrete)):
        start = np.asarray(getattr(model.action_space, "start", 0))
        return np.asarray(actions) + start.reshape(-1) if np.any(start) else actions
    if not isinstance(model.action_space, spaces.Box):
        return actions
    with th.no_grad():
        return model.policy.env_action(model._tensor(np.asarray(actions, dtype=np.float32))).cpu().numpy()


def own_block(model: Learner) -> slice:
    """:return: the columns of this agent's action in the flat joint action"""
    assert model.joint_action_spaces is not None
    start = sum(flat_dim(sp) for sp in model.joint_action_spaces[: model.agent_index])
    return slice(start, start + flat_dim(model.action_space))


def substitute_own_action(model: Learner, joint_actions: th.Tensor, own: th.Tensor) -> th.Tensor:
    """
    :param joint_actions: ``(batch, joint_action_dim)`` flat joint actions
    :param own: ``(batch, flat_dim(action_space))`` flat executed own actions
    :return: the joint actions ``(b, a^{-i})`` with agent i's block replaced by ``own``
    """
    joint = joint_actions.clone()
    joint[:, model._own_block] = own
    return joint


def q_values(model: Learner, x: th.Tensor, actions: th.Tensor, own: th.Tensor | None = None) -> th.Tensor:
    """
    :param x: ``(batch, ...)`` the critic's input without the own action (joint critics: ``[s, a]``, which
        holds it already)
    :param actions: ``(batch, ...)`` own policy-space actions
    :param own: ``(batch, k)`` the own action as the critic reads it, where the caller has it; else encoded from
        ``actions``. The compatible critic needs it: it reads the action standardised by the policy that acted
    :return: ``(batch,)`` ``Q(x, a^i)`` (V critics and joint critics ignore ``actions``)
    """
    if model.critic_kind == "v" or model.joint_critic:
        return model.policy.critic_values(x).squeeze(1)
    if model._q_takes_action:
        if own is None:
            if getattr(model.policy, "critic_architecture", "mlp") == "compatible":
                raise ValueError("the compatible critic reads the standardised action: pass own")
            own = model.encode_own_actions(actions)
        return model.policy.critic_values(th.cat([x, own], dim=1)).squeeze(1)
    return model.policy.critic_values(x).gather(1, actions.long().view(-1, 1)).squeeze(1)


def critic_batch_input(model: Learner, batch: Any) -> th.Tensor:
    """
    :param batch: a minibatch of the rollout buffer
    :return: the critic's input without the own action, as :func:`critic_x` builds it on the rollout
    """
    if model.joint_critic:
        # A joint compatible critic reads every agent's standardised action in place of the joint action.
        joint = batch.critic_actions if model.joint_compatible_critic else batch.joint_actions
        return th.cat([batch.states, joint], dim=1)
    if model.critic_input == "obs":
        return model._tensor(flatten_batch(model.observation_space, batch.observations.cpu().numpy()))
    return batch.states


def standardised_rollout_actions(model: Learner) -> np.ndarray:
    """
    :return: ``(n_steps, n_envs, action_dim)`` the rollout's own actions standardised by the policy that acted,
        ``z = (u − m(o)) / σ(o)``: what a compatible critic reads (call it before the policy's update)
    """
    buf = model.rollout_buffer
    obs = model._tensor(buf.flat("observations"))
    actions = model._tensor(buf.flat("actions").reshape(len(obs), *(model.action_space.shape or ())))
    z = model.policy.standardised_actions(obs, actions)
    return z.cpu().numpy().reshape(model.n_steps, model.n_envs, -1)


# ------------------------------------------------------------------ the update (step 6)
def update_learning_rate(model: Learner) -> None:
    """
    Set the actor's and the critic's learning rates for this update, and record them.
    """
    # An actor's warm-up is its rate's (schedules.Warmup).
    actor_lr, critic_lr = (
        rate.at(model._step) if isinstance(rate, StepDecay) else schedule(model._current_progress_remaining)
        for rate, schedule in (
            (model.learning_rate, model.lr_schedule),
            (model.critic_learning_rate, model.critic_lr_schedule),
        )
    )
    model.logger.record("train/learning_rate", actor_lr)
    model.logger.record("train/critic_learning_rate", critic_lr)
    actor_group, critic_group = model.policy.optimizer.param_groups
    actor_group["lr"], critic_group["lr"] = actor_lr, critic_lr


def optimized_parameters(model: Learner) -> list[th.Tensor]:
    """
    :return: the parameters its policy optimiser steps (not a shared critic that another agent owns)
    """
    return [p for group in model.policy.optimizer.param_groups for p in group["params"]]


def batch_actions(model: Learner, batch: Any) -> th.Tensor:
    """:return: a minibatch's own actions as the policy and critic read them (indices for Discrete actions)"""
    return batch.actions.long().flatten() if isinstance(model.action_space, spaces.Discrete) else batch.actions


class AgentMinibatches:
    """
    One agent's minibatches for :func:`~sb3_deco.common.agent.update_loop.run_update`: SB3's ``get()`` on its rollout
    buffer (a fresh order per epoch, from the streams it runs in), its policy's ``evaluate_actions`` and its critic
    through :meth:`q_values`, torch's ``clip_grad_norm_`` and its own optimiser.

    :param model: the learner
    """

    def __init__(self, model: Learner):
        self.model = model
        self.optimizer = model.policy.optimizer
        # Only the parameters its optimiser steps: a shared critic may hold another agent's gradients.
        self.parameters = model._optimized_parameters()
        self.critic_parameters = list(model.policy.critic.parameters())

    def passes(self, epoch: int, critic_only: bool) -> Iterator[ForwardPass]:
        model = self.model
        for batch in model.rollout_buffer.get(model.batch_size):
            actions = batch_actions(model, batch)
            log_prob = entropy = None
            if not critic_only:
                log_prob, entropy = model.policy.evaluate_actions(batch.observations, actions)
            values = None
            if model.trains_critic:
                values = model.q_values(model._critic_batch_input(batch), actions, batch.critic_actions)
            yield ForwardPass(log_prob, entropy, batch.old_log_prob, batch.advantages, values, batch.returns)

    def clip_gradients(self, max_norm: float, critic_only: bool) -> None:
        th.nn.utils.clip_grad_norm_(self.critic_parameters if critic_only else self.parameters, max_norm)

    def finish(self, agents: Sequence[int] | None = None) -> None:
        """Nothing to write back: the agent's own tensors were stepped."""


def record_train(
    model: Learner,
    pg_losses: list[float],
    value_losses: list[float],
    entropy_losses: list[float],
    clip_fractions: list[float],
    clip_range: float | None,
    approx_kl: list[float],
    n_epochs: int,
) -> None:
    """
    The end of an update (:func:`~sb3_deco.common.agent.update_loop.run_update`): counters, SB3's ``train/`` records,
    the checks.

    :param pg_losses: the policy-gradient losses of the minibatches the agent took part in
    :param value_losses: the critic losses (empty when the agent does not train its critic)
    :param entropy_losses: the entropy losses
    :param clip_fractions: the PPO clip fractions (empty without clipping)
    :param clip_range: the clip range used (None without clipping)
    :param approx_kl: the approximate KLs of the minibatches of the last epoch it ran
    :param n_epochs: the epochs it began (``n_epochs``, or fewer after a KL early stop), counted as SB3 counts them
    """
    model._n_updates += n_epochs
    buf = model.rollout_buffer
    if pg_losses:
        model.logger.record("train/policy_gradient_loss", float(np.mean(pg_losses)))
        model.logger.record("train/entropy_loss", float(np.mean(entropy_losses)))
    if value_losses:
        model.logger.record("train/value_loss", float(np.mean(value_losses)))
    if clip_fractions:
        model.logger.record("train/clip_fraction", float(np.mean(clip_fractions)))
        model.logger.record("train/clip_range", clip_range)
    if approx_kl:
        model.logger.record("train/approx_kl", float(np.mean(approx_kl)))
    model.logger.record("train/explained_variance", explained_variance(buf.values.flatten(), buf.returns.flatten()))
    model.logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    model.logger.record("deco/mu", model.mu)
    model.check_finite(model.policy, "policy", "actor and critic after train()")
