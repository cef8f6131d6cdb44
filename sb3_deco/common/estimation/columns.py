"""What a team-reward estimator reads of the joint action: :func:`estimator_columns` and :func:`term_members`.

The paper's estimator reads the whole joint action; the ``κ``-hop one (``EstimatorConfig.neighbours``) its own
action's block and the mean of its neighbours' blocks; a ``form="terms"`` estimator the blocks of its
neighbourhood side by side (:class:`~sb3_deco.common.estimation.config.EstimatorConfig`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces

from sb3_deco.common.estimation.config import EstimatorConfig
from sb3_deco.common.utils import flat_dim


def estimator_columns(
    config: EstimatorConfig, action_spaces: Sequence[spaces.Space], agent_index: int
) -> tuple[np.ndarray | None, np.ndarray, int]:
    """
    The columns of the joint action that a team-reward estimator reads (``config.neighbours``): all of them by
    default, else the own action's block and the mean of the neighbours' blocks.

    :param config: the estimator's settings
    :param action_spaces: every agent's action space, in agent order
    :param agent_index: this agent's index
    :return: the own action's columns (None: the whole joint action), the neighbours' ``(k, block)`` columns, and
        the size of what the estimator reads of the joint action
    :raises ValueError: for neighbours on unequal action spaces, or indices that are not other agents'
    """
    sizes = [flat_dim(sp) for sp in action_spaces]
    if config.form == "terms":  # the neighbourhood's blocks side by side, in agent order
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        members = term_members(config, sizes, agent_index)
        columns = np.concatenate([np.arange(offsets[j], offsets[j + 1]) for j in members])
        return columns, np.zeros((0, 0), dtype=np.int64), len(columns)
    if config.neighbours is None:
        return None, np.zeros((0, 0), dtype=np.int64), sum(sizes)
    if len(set(sizes)) != 1:
        raise ValueError(f"estimator neighbours need equal action spaces, got action sizes {sizes}")
    bad = [j for j in config.neighbours if not 0 <= j < len(sizes) or j == agent_index]
    if bad:
        raise ValueError(f"estimator neighbours must be other agents' indices in 0..{len(sizes) - 1}, got {bad}")
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    block = np.arange(sizes[0])
    neighbours = np.stack([offsets[j] + block for j in config.neighbours] or [block[:0]])
    return offsets[agent_index] + block, neighbours, 2 * sizes[0]


def term_members(config: EstimatorConfig, sizes: Sequence[int], agent_index: int) -> list[int]:
    """
    :param config: the settings of a ``form="terms"`` estimator
    :param sizes: every agent's flat action size
    :param agent_index: this agent's index
    :return: the agents whose actions its term reads, itself included, in agent order (all without ``neighbours``)
    :raises ValueError: for indices that are not other agents'
    """
    if config.neighbours is None:
        return list(range(len(sizes)))
    bad = [j for j in config.neighbours if not 0 <= j < len(sizes) or j == agent_index]
    if bad:
        raise ValueError(f"estimator neighbours must be other agents' indices in 0..{len(sizes) - 1}, got {bad}")
    return sorted({agent_index, *config.neighbours})
