"""Deep copies of a test bed in its simulation state.

PettingZoo envs pickle through ``EzPickle``, which rebuilds an env from its constructor's arguments, and
``copy.deepcopy`` goes the same way: the copy is a fresh env, before its first ``reset``. A one-step counterfactual
(:func:`sb3_deco.common.team.diagnostics.own_direction_r2`) needs a copy that steps on from the env's state as the
env itself would, random generator included.
"""

from __future__ import annotations

import copy
from typing import Any


class CopiesState:
    """A mixin whose ``copy.deepcopy`` copies every attribute of the env (its state), not its constructor's call."""

    def __deepcopy__(self, memo: dict[int, Any]) -> Any:
        new = object.__new__(type(self))
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))
        return new
