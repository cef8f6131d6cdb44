"""The "-Central" baselines of the paper's experiments (docs/algorithms.md): the true team reward, no consensus."""

from __future__ import annotations

import numpy as np

from sb3_deco.qdeco.qdeco import QDeco
from sb3_deco.vdeco.vdeco import VDeco


class QCentral(QDeco):
    """
    Q-Central: one COMA-style critic ``Q(s, a)`` on the joint action, shared by every agent and trained on the
    true team reward ``r̄``; agent i's advantage is ``Q(s, a) − Σ_b π^i(b | o^i) Q(s, (b, a^{-i}))``, with each
    own action ``b`` substituted into agent i's block of the canonical joint action.

    The critic reads ``[s, a^1, ..., a^N]`` in agent order, the same layout for every agent, so one network
    serves all (agent 0 trains it on the team's transitions, which every agent shares). COMA's agent-id input
    is not needed: the critic's target ``r̄`` is the same for every agent, and the substitution that makes the
    baseline agent-specific happens outside the network.

    With ``policy_kwargs={"critic_architecture": "compatible"}`` (Gaussian Box actions) the critic is
    ``V(s) + Σ_j h_j(s) · z^j`` on every agent's standardised action, whose counterfactual baseline is exact
    (docs/algorithms.md, "Critics for Eq. 5").

    A centralised-training reference: it needs every agent's reward. Train it through
    :class:`~sb3_deco.common.team.team.DecoTeam`; parameters as :class:`~sb3_deco.QDeco`.
    """

    uses_reward_estimator = False
    consensus_on = ()
    reward_source = "team"
    joint_critic = True
    shares_critic = True


class VCentral(VDeco):
    """
    V-Central: a shared state-value critic ``V(s)`` trained on the true team reward ``r̄``, and TD(λ)
    advantages of ``r̄`` for every actor.

    A centralised-training reference: it needs every agent's reward. Train it through
    :class:`~sb3_deco.common.team.team.DecoTeam`; parameters as :class:`~sb3_deco.VDeco`.
    """

    uses_reward_estimator = False
    uses_truncated_estimator = False
    consensus_on = ()
    reward_source = "team"
    shares_critic = True

    def _actor_rewards(self, r_hat: np.ndarray) -> np.ndarray:
        return r_hat


class QCentralPerAgent(QCentral):
    """
    Q-Central with one joint critic per agent instead of one shared critic: the ablation of sharing.

    Every agent's critic has the same canonical ``[s, a]`` layout and the same target ``r̄``; they differ only in
    their initial weights and in the bootstrap's own-action expectation. Not one of the paper's variants.
    """

    shares_critic = False
