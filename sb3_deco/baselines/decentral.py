"""The "-Decentral" baselines: Zhang et al., "Fully decentralized multi-agent reinforcement learning with
networked agents" (ICML 2018), consensus on the critic parameters."""

from __future__ import annotations

import numpy as np

from sb3_deco.qdeco.qdeco import QDeco
from sb3_deco.vdeco.vdeco import VDeco


class QDecentral(QDeco):
    """
    Q-Decentral: each agent's critic ``Q(s, a; ω^i)`` on the joint action is trained on its own reward
    (``r^i − μ^i`` with the average objective; ``μ^i`` stays local), and consensus mixes ``ω`` only. The advantage
    is ``Q(s, a; ω^i) − Σ_b π^i(b | o^i) Q(s, (b, a^{-i}); ω^i)``.

    Every agent's critic reads the joint action in one canonical layout ``[s, a^1, ..., a^N]`` and starts from
    the same initial weights, so averaging ``ω`` slot by slot averages functions that mean the same thing. The
    joint compatible critic (``critic_architecture="compatible"``) reads every agent's standardised action in place
    of ``a``, as :class:`~sb3_deco.baselines.QCentral`'s does.

    The critic's local step is the previous ``train()``; it is mixed before the next rollout's values are
    computed. Train it through :class:`~sb3_deco.common.team.team.DecoTeam`; parameters as :class:`~sb3_deco.QDeco`.
    """

    uses_reward_estimator = False
    consensus_on = ("critic",)
    reward_source = "private"
    joint_critic = True


class VDecentral(VDeco):
    """
    V-Decentral: each agent's critic ``V(s; ν^i)`` is trained on its own reward (``μ^i`` stays local);
    consensus mixes ``ν`` and the reward estimator ``λ``, and the actor uses ``R(s, a; λ^i) − μ^i + V(s') − V(s)``.

    Train it through :class:`~sb3_deco.common.team.team.DecoTeam`; parameters as :class:`~sb3_deco.VDeco`.
    """

    uses_truncated_estimator = False
    consensus_on = ("critic", "estimator")
    reward_source = "private"

    def _actor_rewards(self, r_hat: np.ndarray) -> np.ndarray:
        buf = self.rollout_buffer
        return self.predict_team_reward(buf.flat("states"), buf.flat("joint_actions"))
