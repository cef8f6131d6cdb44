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
    V-Independent: independent PPO-style learners, each with a value critic and TD(λ) advantages of its own
    reward ``r^i``; no estimator, no consensus.

    At the defaults (``critic_input="state"``) each critic reads the global state, ``V^i(s)``: independent actors
    with a state critic, the critic input of MAPPO (Yu et al., 2022) on each agent's own reward. The tables that
    call it "IPPO" ran it so. ``critic_input="obs"`` gives each critic the agent's own observation, ``V^i(o^i)``:
    IPPO as de Witt et al. (2020) define it, fully decentralised in training too.
    """

    uses_reward_estimator = False
    uses_truncated_estimator = False
    consensus_on = ()
    reward_source = "private"

    def _actor_rewards(self, r_hat: np.ndarray) -> np.ndarray:
        return r_hat
