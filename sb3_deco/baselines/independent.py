"""The Independent ablation: each agent learns from its own reward alone, with no communication."""

from __future__ import annotations

import numpy as np

from sb3_deco.qdeco.qdeco import QDeco
from sb3_deco.vdeco.vdeco import VDeco


class QIndependent(QDeco):
    """
    Q-Independent: Q-Deco's truncated critic ``Q̃^i(s, a^i)`` and counterfactual advantage, trained on the
    agent's own reward ``r^i``; no estimator, no consensus. What consensus buys is Q-Deco minus this.
    """

    uses_reward_estimator = False
    consensus_on = ()
    reward_source = "private"


class VIndependent(VDeco):
    """
    V-Independent: a state-value critic and TD(λ) advantages of the agent's own reward ``r^i``; no estimator,
    no consensus.
    """

    uses_reward_estimator = False
    uses_truncated_estimator = False
    consensus_on = ()
    reward_source = "private"

    def _actor_rewards(self, r_hat: np.ndarray) -> np.ndarray:
        return r_hat
