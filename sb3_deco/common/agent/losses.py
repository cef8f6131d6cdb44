"""The update maths of one agent, written once for the per-agent learners and the batched linear path.

Each function returns per-sample terms. A per-agent learner averages them over its minibatch; the batched
path (:mod:`sb3_deco.contrib.linear.batched_team`, one sample per agent per step) sums them over agents, which gives
every agent the gradient of its own loss because the agents' parameters are disjoint.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th


def policy_gradient_loss(
    log_prob: th.Tensor, advantages: th.Tensor, old_log_prob: th.Tensor | None = None, clip_range: float | None = None
) -> th.Tensor:
    """
    The actor's loss per sample: ``−Ã log π(a | o)`` (the paper's plain step ``θ ← θ + β Ã ∇ log π``), or PPO's
    clipped surrogate ``−min(Ã ρ, Ã clip(ρ, 1 ± ε))`` with ``ρ = π / π_old``.

    :param log_prob: ``log π(a | o)`` of the actions taken
    :param advantages: their advantages ``Ã``
    :param old_log_prob: the log-probabilities at collection time (PPO only)
    :param clip_range: PPO's ``ε``; None for the plain policy gradient
    :return: the loss terms, same shape as ``log_prob``
    """
    if clip_range is None:
        return -(advantages * log_prob)
    assert old_log_prob is not None
    ratio = th.exp(log_prob - old_log_prob)
    return -th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range))


def critic_loss(targets: th.Tensor, values: th.Tensor) -> th.Tensor:
    """
    The critic's squared TD error per sample, ``(y − Q)²``. With ``vf_coef = 0.5`` and SGD its step is the
    paper's critic step ``ω ← ω + α (y − Q) ∇Q`` (Alg. 1, line 10).

    :param targets: the TD(λ)/SARSA targets ``y`` (no gradient flows through them)
    :param values: the critic's values of the samples
    """
    return (targets.detach() - values) ** 2


class ActorCriticLoss(NamedTuple):
    """The terms of one minibatch's actor-critic loss, reduced over the last (sample) dimension."""

    loss: th.Tensor
    policy_loss: th.Tensor
    entropy_loss: th.Tensor
    value_loss: th.Tensor | None
    clip_fraction: th.Tensor | None


def actor_critic_loss(
    log_prob: th.Tensor,
    entropy: th.Tensor | None,
    old_log_prob: th.Tensor,
    advantages: th.Tensor,
    values: th.Tensor | None,
    returns: th.Tensor,
    clip_range: float | None,
    normalize_advantage: bool,
    ent_coef: float,
    vf_coef: float,
) -> ActorCriticLoss:
    """
    PPO's loss on one minibatch (SB3's ``PPO.train``, with the Deco critic): the policy loss, the entropy bonus
    (``−mean(−log π)`` where the distribution has no closed-form entropy) and the critic loss. Every argument is
    ``(..., batch)``: one agent's ``(batch,)``, or ``(N, batch)`` for a stacked team
    (:mod:`~sb3_deco.common.agent.stacked_update`); the terms are reduced over the last dimension.

    :param values: the critic's values of the samples, or None for an agent that does not train its critic
    :return: the loss and its terms, each ``(...)``
    """
    if normalize_advantage and advantages.shape[-1] > 1:
        advantages = (advantages - advantages.mean(-1, keepdim=True)) / (advantages.std(-1, keepdim=True) + 1e-8)
    policy_loss = policy_gradient_loss(log_prob, advantages, old_log_prob, clip_range).mean(-1)
    clip_fraction = None
    if clip_range is not None:
        ratio = th.exp(log_prob - old_log_prob)
        clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float(), -1)
    entropy_loss = -th.mean(entropy, -1) if entropy is not None else -th.mean(-log_prob, -1)
    loss = policy_loss + ent_coef * entropy_loss
    value_loss = None
    if values is not None:
        value_loss = critic_loss(returns, values).mean(-1)
        loss = loss + vf_coef * value_loss
    return ActorCriticLoss(loss, policy_loss, entropy_loss, value_loss, clip_fraction)


def counterfactual_baseline(q_values: th.Tensor, probs: th.Tensor) -> th.Tensor:
    """
    :param q_values: ``(batch, n_actions)`` ``Q̃(s, b)`` for every own action ``b``
    :param probs: ``(batch, n_actions)`` ``π(b | o)``
    :return: ``(batch,)`` the baseline of Eq. 5, ``Σ_b π(b | o) Q̃(s, b)``
    """
    return (probs * q_values).sum(dim=1)


def counterfactual_advantage(q_values: th.Tensor, probs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    The truncated counterfactual advantage of Eq. 5: ``Ã(s, a^i) = Q̃(s, a^i) − Σ_b π(b | o) Q̃(s, b)``.

    By construction ``Σ_b π(b | o) Ã(s, b) = 0``.

    :param q_values: ``(batch, n_actions)`` ``Q̃(s, b)`` for every own action ``b``
    :param probs: ``(batch, n_actions)`` ``π(b | o)``
    :param actions: ``(batch,)`` the actions taken
    :return: ``(batch,)`` the advantages of the actions taken
    """
    return q_values.gather(1, actions.long().view(-1, 1)).squeeze(1) - counterfactual_baseline(q_values, probs)
