"""Q-Deco and V-Deco with the true team reward ``r̄`` in place of their consensus estimate ``r̂``: oracle ablations.

Each reads every agent's reward, so neither is a decentralised learner. Against Deco at the same settings they
change only the reward the critic (and V-Deco's truncated ``R(s, a^i; ζ)``) learns from, which tells how far any
estimate of ``r̄`` could move Deco on a task; against Q-Central and V-Central they differ in the critic (one per
agent, on the agent's own action). The study scripts (``spread_paper.py``, ``traffic_study.py``) train them by name.
"""

from __future__ import annotations

from typing import Any

import sb3_deco


class QDecoOnTeamReward(sb3_deco.QDeco):
    """Q-Deco whose truncated critic learns from the true team reward ``r̄``, not the consensus estimate ``r̂``."""

    uses_reward_estimator = False
    consensus_on = ()
    reward_source = "team"


class VDecoOnTeamReward(sb3_deco.VDeco):
    """V-Deco whose critic and truncated ``R(s, a^i; ζ)`` learn from the true team reward ``r̄`` in place of ``r̂``."""

    uses_reward_estimator = False
    consensus_on = ()
    reward_source = "team"


#: The study scripts' pairs for the oracles (variant keys): Deco and Deco on the terms against the oracle of their
#: family, and each oracle against IPPO.
COMPARISONS = [
    (f"{f}deco{kind}", other)
    for f in "qv"
    for kind, other in (("", f"{f}deco_oracle"), ("_terms", f"{f}deco_oracle"), ("_oracle", "vindependent"))
]


def learner_class(name: str) -> Any:
    """:return: the learner class ``name``: sb3_deco's, or one of this module's oracles"""
    return getattr(sb3_deco, name, None) or globals()[name]
