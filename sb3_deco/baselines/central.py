"""The "-Central" baselines of the paper's experiments (DESIGN.md §2): the true team reward, no consensus."""

from __future__ import annotations

import numpy as np

from sb3_deco.qdeco.qdeco import QDeco
from sb3_deco.vdeco.vdeco import VDeco


class QCentral(QDeco):
    """
    Q-Central: a COMA-style critic ``Q(s, a)`` on the joint action, trained on the true team reward ``r̄``;
    agent i's advantage is ``Q(s, a) − Σ_b π^i(b | o^i) Q(s, (b, a^{-i}))``.

    Each agent keeps its own joint critic: it reads ``(s, a^{-i})`` and outputs one value per own action, a
    layout that differs from agent to agent (COMA shares one network by adding an agent-id input instead).

    A centralised-training reference: it needs every agent's reward. Train it through
    :class:`~sb3_deco.common.team.DecoTeam`; parameters as :class:`~sb3_deco.QDeco`.
    """

    uses_reward_estimator = False
    consensus_on = ()
    reward_source = "team"
    joint_critic = True


class VCentral(VDeco):
    """
    V-Central: a shared state-value critic ``V(s)`` trained on the true team reward ``r̄``, and TD(λ)
    advantages of ``r̄`` for every actor.

    A centralised-training reference: it needs every agent's reward. Train it through
    :class:`~sb3_deco.common.team.DecoTeam`; parameters as :class:`~sb3_deco.VDeco`.
    """

    uses_reward_estimator = False
    uses_truncated_estimator = False
    consensus_on = ()
    reward_source = "team"
    shares_critic = True

    def _actor_rewards(self, r_hat: np.ndarray) -> np.ndarray:
        return r_hat
