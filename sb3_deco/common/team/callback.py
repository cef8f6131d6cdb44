"""``TeamCallback``, the base class of callbacks that run once per team, and the agents' own SB3 callbacks.

The base class is apart from the team callbacks themselves (:mod:`~sb3_deco.common.team.callbacks`) so that the team
can recognise one without importing what they use (checkpoints, evaluation).
"""

from __future__ import annotations

import copy
from typing import Any

from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    ConvertCallback,
    ProgressBarCallback,
)


class TeamCallback:
    """
    Base class of team-level callbacks: override :meth:`_on_update` (and the other hooks as needed).

    :param verbose: 1 prints what the callback does
    """

    def __init__(self, verbose: int = 0):
        self.verbose = verbose
        #: The team, from :meth:`init_callback` on.
        self.team: Any = None

    def init_callback(self, team: Any) -> None:
        """Called by :meth:`DecoTeam.learn` before training starts."""
        self.team = team
        self._on_training_start()

    def on_update(self) -> bool:
        """Called after every rollout's update; returning False stops training."""
        return self._on_update()

    def on_training_end(self, interrupted: bool) -> None:
        """Called when ``learn`` returns or is interrupted (``interrupted``: by an exception, e.g. Ctrl-C)."""
        self._on_training_end(interrupted)

    def _on_training_start(self) -> None:
        pass

    def _on_update(self) -> bool:
        return True

    def _on_training_end(self, interrupted: bool) -> None:
        pass

    @property
    def num_timesteps(self) -> int:
        assert self.team is not None
        return self.team.num_timesteps


def _prefix_checkpoints(callback: BaseCallback, agent: str) -> None:
    # N copies of a CheckpointCallback would overwrite each other's files.
    if isinstance(callback, CheckpointCallback):
        callback.name_prefix = f"{callback.name_prefix}_{agent}"
    for child in getattr(callback, "callbacks", []):
        _prefix_checkpoints(child, agent)


def agent_callbacks(agents: list[str], items: list[Any], progress_bar: bool) -> list[BaseCallback]:
    """
    :param agents: the learners, in order
    :param items: SB3 callbacks or functions, as passed to ``learn``
    :param progress_bar: add one progress bar, to the first agent's list (it counts the joint steps)
    :return: one ``CallbackList`` per agent: the first agent gets the user's objects, the others deep copies (taken
        before any is modified), each ``CheckpointCallback`` prefixed with its agent's name; plain functions are
        shared, SB3 wraps them per model
    """
    per_agent = [
        [cb if i == 0 or not isinstance(cb, BaseCallback) else copy.deepcopy(cb) for cb in items]
        for i in range(len(agents))
    ]
    lists: list[BaseCallback] = []
    for agent, cbs in zip(agents, per_agent, strict=True):
        for cb in cbs:
            if isinstance(cb, BaseCallback):
                _prefix_checkpoints(cb, agent)
        if progress_bar and agent == agents[0]:
            cbs.append(ProgressBarCallback())
        lists.append(CallbackList([cb if isinstance(cb, BaseCallback) else ConvertCallback(cb) for cb in cbs]))
    return lists
