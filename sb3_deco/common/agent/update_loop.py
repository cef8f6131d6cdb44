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

SB3's KL early stop is here: every minibatch's approximate KL ``mean((ρ − 1) − log ρ)`` between the rollout's
policy and the current one is logged (``train/approx_kl``, the mean over the last epoch run, as SB3 logs it), and
with ``target_kl`` set an agent whose KL exceeds ``1.5 * target_kl`` takes no further step in this update (the
minibatch that exceeded it included), as SB3's ``PPO.train()`` does. Alike agents stacked decide each for itself:
one that stops has its update finished there (:meth:`Minibatches.finish` of it writes its parameters and optimiser
state back as they are) while the others go on, so its update is the one it would run alone. Its rows stay in the
stack, since removing them would re-stack every tensor mid-update, and its loss is not merely masked, since the
stacked step would still move it (Adam's momentum moves a row whose gradient is 0, and its step count goes on).
The records count only the minibatches an agent took part in. The critic-only epochs run after an early stop too:
they fit the critic and leave the policy, hence the KL, as it is. A stacked update draws every epoch's minibatch
orders in advance, so after an early stop the random streams are past draws that the agent alone would not make
(``docs/decisions.md``, the update loop).

The online linear team (:class:`~sb3_deco.contrib.linear.batched_team.BatchedLinearTeam`) is not a caller: its
step is one TD(0) sample per agent, with no epochs, minibatches, clipping or optimiser, and separate plain SGD
rates for the actor and the critic. It shares the per-sample terms of :mod:`~sb3_deco.common.agent.losses`; passing it
through this loop would change the order of its sums, and so the linear study's numbers, for no gain in clarity.
"""

from __future__ import annotations

import math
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

    def finish(self, agents: Sequence[int] | None = None) -> None:
        """
        End the update: put the parameters where their owners read them.

        :param agents: end it for these agents only (rows of the terms), which stop early while the others go on:
            their parameters and optimiser states end the update as they are now, whatever later steps do to the
            others. The loop asks only while some agent still steps, so never of one agent's minibatches. None:
            every agent (once each)
        """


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


def approx_kl(log_prob: th.Tensor, old_log_prob: th.Tensor) -> th.Tensor:
    """
    SB3's estimate of the KL divergence from the rollout's policy to the current one (Schulman's ``k3``).

    :return: ``mean((ρ − 1) − log ρ)`` with ``ρ = π / π_old``, over the last (sample) dimension, without gradient
    """
    with th.no_grad():
        log_ratio = log_prob - old_log_prob
        return th.mean((th.exp(log_ratio) - 1) - log_ratio, -1)


class KLStop:
    """
    Each agent's KL early stop (SB3's ``target_kl``) during one update: which agents still step, and how many epochs
    each began (SB3's ``_n_updates`` counts those).

    :param models: the agents, in the order of the rows of the terms
    """

    def __init__(self, models: Sequence[Learner]):
        self.models = models
        #: per agent, the KL above which it stops (``inf``: never)
        self.bounds = [math.inf if m.target_kl is None else 1.5 * m.target_kl for m in models]
        self.checks = any(math.isfinite(b) for b in self.bounds)
        #: per agent, whether it still takes steps
        self.active = [True] * len(models)
        #: per agent, the epochs it began
        self.epochs = [0] * len(models)

    def begin_epoch(self) -> bool:
        """:return: whether any agent still steps (then it begins the epoch)"""
        for i, active in enumerate(self.active):
            self.epochs[i] += active
        return any(self.active)

    def stopping(self, kl: th.Tensor, epoch: int) -> list[int]:
        """
        :param kl: ``()`` or ``(N,)`` the minibatch's :func:`approx_kl`
        :param epoch: the epoch's index (for the message)
        :return: the agents that stop at this minibatch, before its step (printed where their ``verbose >= 1``)
        """
        if not self.checks:
            return []
        values = kl.reshape(-1).tolist()  # one transfer, only where a target is set
        stopped = [i for i, (v, b) in enumerate(zip(values, self.bounds, strict=True)) if self.active[i] and v > b]
        for i in stopped:
            self.active[i] = False
            model = self.models[i]
            if model.verbose >= 1:
                print(f"{model.agent_name}: Early stopping at step {epoch} due to reaching max kl: {values[i]:.2f}")
        return stopped


def run_update(models: Sequence[Learner], batches: Minibatches) -> None:
    """
    The actor-critic update of one agent or of alike agents stacked: the epochs (each agent's ending early where its
    ``target_kl`` says so), the critic-only epochs and the records. The caller sets the learning rates and the
    training mode first.

    :param models: the agents, in the order of the rows of ``batches``'s terms; their update settings are equal
        (:func:`~sb3_deco.common.agent.stacked_update.stacking_obstacle`), and the first one's are used
    :param batches: the forward passes of their minibatches
    """
    first = models[0]
    clip_range = current_clip_range(first)
    stop = KLStop(models)
    # Per minibatch, (N,) or () tensors (kept on the device until the end): policy, value, entropy losses, clips,
    # approximate KLs; with, per entry, the agents that took part and the epoch.
    stats: tuple[list[th.Tensor], ...] = ([], [], [], [], [])
    taken: tuple[list[tuple[list[bool], int]], ...] = ([], [], [], [], [])
    for epoch in range(first.n_epochs):
        if not stop.begin_epoch():
            break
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
            kl = approx_kl(forward.log_prob, forward.old_log_prob)
            values = (terms.policy_loss, terms.value_loss, terms.entropy_loss, terms.clip_fraction, kl)
            for sink, agents, value in zip(stats, taken, values, strict=True):
                if value is not None:
                    sink.append(value.detach())
                    agents.append((list(stop.active), epoch))
            stopped = stop.stopping(kl, epoch)
            if stopped:
                if not any(stop.active):
                    break
                batches.finish(stopped)
            _step(batches, terms.loss, first.max_grad_norm, critic_only=False)
    if first.trains_critic:
        for epoch in range(first.critic_epochs):
            for forward in batches.passes(epoch, critic_only=True):
                assert forward.values is not None
                value_loss = critic_loss(forward.returns, forward.values).mean(-1)
                _step(batches, first.vf_coef * value_loss, first.max_grad_norm, critic_only=True)
                stats[1].append(value_loss.detach())
                taken[1].append(([True] * len(models), epoch))
    batches.finish()
    # Each agent's row: (N, n_minibatches) per statistic, or N empty lists; then only the minibatches it took.
    rows = [th.stack(s).reshape(len(s), -1).T.tolist() if s else [[] for _ in models] for s in stats]
    per_agent = [
        [[v for v, (agents, _) in zip(row[i], entries, strict=True) if agents[i]] for i in range(len(models))]
        for row, entries in zip(rows, taken, strict=True)
    ]
    for i, model in enumerate(models):
        # SB3 logs the KL of the last epoch run.
        last_epoch = stop.epochs[i] - 1
        kls = [v for v, (agents, e) in zip(rows[4][i], taken[4], strict=True) if agents[i] and e == last_epoch]
        model._record_train(
            per_agent[0][i], per_agent[1][i], per_agent[2][i], per_agent[3][i], clip_range, kls, stop.epochs[i]
        )
