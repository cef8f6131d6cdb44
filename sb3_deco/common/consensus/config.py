"""``ConsensusConfig``: how a team's agents mix their parameters, in one object a user passes.

:class:`~sb3_deco.common.team.team.DecoTeam` (``consensus=``) and the team split over processes turn it into the
keywords of their consensus manager (:meth:`ConsensusConfig.manager_kwargs`); the manager checks the values.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from sb3_deco.common.consensus.communicators import Communicator


@dataclass
class ConsensusConfig:
    """
    The options of the consensus step between rollouts (:class:`~sb3_deco.common.consensus.manager.ConsensusManager`):
    ``DecoTeam(..., consensus=ConsensusConfig(rounds=40, fit_blocks=32))``, or the same as a dict. The seed of the
    edge drops is the team's ``seed``.

    :param weights: the mixing weights: ``"metropolis"`` (Metropolis–Hastings weights from the node degrees),
        ``"laplacian"`` (``I − L / (d_1 + d_2)``, ``d_1, d_2`` the two largest degrees), or an ``(N, N)`` doubly
        stochastic matrix on the graph's edges (a team split over processes takes Metropolis only)
    :param rounds: mixing rounds after each rollout's local fit; 0 mixes nothing (each agent learns alone)
    :param fit_blocks: split the reward estimator's local fit into this many blocks with a share of the rounds
        after each (between 1 and ``rounds``), so that fitting and mixing interleave
    :param edge_drop_prob: each round, every edge fails independently with this probability, in ``[0, 1)``
        (the weights are then recomputed on the surviving graph)
    :param allow_disconnected: accept a graph that is not connected (each component then agrees on its own
        average); refused by default because consensus cannot reach the network average
    :param aggregation: ``"mean"`` (the weighted average) or ``"wmsr"`` (resilient: each coordinate drops the
        ``trim`` largest and smallest neighbour values before averaging)
    :param trim: values trimmed at each end by a resilient ``aggregation`` (>= 0)
    :param communicator: how the vectors travel between agents (in-process by default); a test or a study may
        pass one that counts, delays or corrupts messages. Not saved
    """

    weights: str | np.ndarray | list[list[float]] = "metropolis"
    rounds: int = 1
    fit_blocks: int = 1
    edge_drop_prob: float = 0.0
    allow_disconnected: bool = False
    aggregation: str = "mean"
    trim: int = 1
    communicator: Communicator | None = None

    def manager_kwargs(self) -> dict[str, Any]:
        """:return: the keywords of :class:`~sb3_deco.common.consensus.manager.ConsensusManager`, ``name -> value``"""
        # Not dataclasses.asdict: it would deep-copy the communicator and the weight matrix.
        return {f.name: getattr(self, f.name) for f in fields(self)}
