"""The actor-critic update (step 6 of docs/algorithms.md): the epoch/minibatch loop, written once.

:func:`run_update` is SB3's ``PPO.train()`` loop with the Deco critic: per epoch and minibatch the loss of
:func:`~sb3_deco.common.agent.losses.actor_critic_loss` (the clipped or plain policy gradient, the entropy bonus, the
critic's squared TD error), the backward pass, each agent's gradient-norm clip and the optimiser step; then
``critic_epochs`` passes that fit the critic alone; then SB3's ``train/`` records. It runs one agent
(:meth:`DecoOnPolicyAlgorithm.train <sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm.train>`) or a team's
alike agents at once (:func:`~sb3_deco.common.agent.stacked_update.train_stacked`). The two differ only in their
:class:`Minibatches`, which form each minibatch's forward pass and own the optimiser and the clip:

- :class:`~sb3_deco.common.agent.update.AgentMinibatches`: one agent's rollout buffer, its policy's
  ``evaluate_actions`` and ``q_values``, torch's ``clip_grad_norm_`` and its own optimiser; terms ``(batch,)``;
- :class:`~sb3_deco.common.agent.stacked_update.StackedMinibatches`: the agents' rollouts and parameters stacked, one
  batched pass of all networks; terms ``(N, batch)``, each agent's row its own.

A change to the update (a new loss term, an early stop) is made here once, for both.

The online linear team (:class:`~sb3_deco.contrib.linear.batched_team.BatchedLinearTeam`) is not a caller: its
step is one TD(0) sample per agent, with no epochs, minibatches, clipping or optimiser, and separate plain SGD
rates for the actor and the critic. It shares the per-sample terms of :mod:`~sb3_deco.common.agent.losses`; passing it
through this loop would change the order of its sums, and so the linear study's numbers, for no gain in clarity.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, NamedTuple, Protocol

import torch as th

from sb3_deco.common.agent.losses import actor_critic_loss, critic_loss

if TYPE_CHECKING:
    from sb3_deco.common.agent.learner import Learner


class ForwardPass(NamedTuple):
    """
    One minibatch's forward pass: one agent's ``(batch,)`` tensors, or ``(N, batch)`` for N agents stacked. A
    critic-only pass has only ``values`` and ``returns``.
    """

    #: ``log π(a | o)`` of the minibatch's actions under the current policy
    log_prob: th.Tensor | None
    #: the policy's entropy, where it has a closed form
    entropy: th.Tensor | None
    #: ``log π_old(a | o)`` at collection time
    old_log_prob: th.Tensor | None
    #: the advantages ``Ã``
    advantages: th.Tensor | None
    #: the critic's values, or None for an agent that does not train its critic
    values: th.Tensor | None
    #: the critic's TD(λ) targets
    returns: th.Tensor


class Minibatches(Protocol):
    """How an update forms its minibatches' forward passes, and steps the parameters they depend on."""

    #: the optimiser that steps the parameters
    optimizer: th.optim.Optimizer

    def passes(self, epoch: int, critic_only: bool) -> Iterator[ForwardPass]:
        """
        :param epoch: the epoch's index
        :param critic_only: the critic's values alone (the critic-only epochs)
        :return: the epoch's forward passes, each formed when the loop asks for it (after the previous step)
        """

    def clip_gradients(self, max_norm: float, critic_only: bool) -> None:
        """Clip each agent's gradient norm to ``max_norm`` (the critic's alone in the critic-only epochs)."""

    def finish(self) -> None:
        """End the update: put the parameters where their owners read them."""


def current_clip_range(model: Learner) -> float | None:
    """:return: the PPO clip range of this update, or None for the plain policy gradient"""
    schedule = model.clip_range_schedule
    return None if schedule is None else float(schedule(model._current_progress_remaining))


def _step(batches: Minibatches, loss: th.Tensor, max_grad_norm: float, critic_only: bool) -> None:
    batches.optimizer.zero_grad()
    # One backward pass of the agents' summed losses: their parameters are disjoint, so each gets its own gradient.
    loss.sum().backward()
    batches.clip_gradients(max_grad_norm, critic_only)
    batches.optimizer.step()


def run_update(models: Sequence[Learner], batches: Minibatches) -> None:
    """
    The actor-critic update of one agent or of alike agents stacked: the epochs, the critic-only epochs and the
    records. The caller sets the learning rates and the training mode first.

    :param models: the agents, in the order of the rows of ``batches``'s terms; their update settings are equal
        (:func:`~sb3_deco.common.agent.stacked_update.stacking_obstacle`), and the first one's are used
    :param batches: the forward passes of their minibatches
    """
    first = models[0]
    clip_range = current_clip_range(first)
    # Per minibatch, (N,) or () tensors (kept on the device until the end): policy, value, entropy losses, clips.
    stats: tuple[list[th.Tensor], ...] = ([], [], [], [])
    for epoch in range(first.n_epochs):
        for forward in batches.passes(epoch, critic_only=False):
            assert forward.log_prob is not None and forward.old_log_prob is not None
            assert forward.advantages is not None
            terms = actor_critic_loss(
                forward.log_prob,
                forward.entropy,
                forward.old_log_prob,
                forward.advantages,
                forward.values,
                forward.returns,
                clip_range,
                first.normalize_advantage,
                first.ent_coef,
                first.vf_coef,
            )
            _step(batches, terms.loss, first.max_grad_norm, critic_only=False)
            for sink, value in zip(
                stats, (terms.policy_loss, terms.value_loss, terms.entropy_loss, terms.clip_fraction), strict=True
            ):
                if value is not None:
                    sink.append(value.detach())
    if first.trains_critic:
        for epoch in range(first.critic_epochs):
            for forward in batches.passes(epoch, critic_only=True):
                assert forward.values is not None
                value_loss = critic_loss(forward.returns, forward.values).mean(-1)
                _step(batches, first.vf_coef * value_loss, first.max_grad_norm, critic_only=True)
                stats[1].append(value_loss.detach())
    batches.finish()
    # Each agent's row: (N, n_minibatches) per statistic, or N empty lists.
    per_agent = [th.stack(s).reshape(len(s), -1).T.tolist() if s else [[] for _ in models] for s in stats]
    for i, model in enumerate(models):
        model._record_train(per_agent[0][i], per_agent[1][i], per_agent[2][i], per_agent[3][i], clip_range)
