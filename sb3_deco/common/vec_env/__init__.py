"""The joint env: ParallelEnv copies in process or in workers, batched envs, and the per-agent ``VecEnv`` views.

Before the move into folders, ``sb3_deco.common.vec_env`` was one module, now :mod:`sb3_deco.common.vec_env.joint`; its
names still resolve from here (``from sb3_deco.common.vec_env import JointVecEnv``), imported when first asked for.
"""

from __future__ import annotations

import importlib
from typing import Any


def __getattr__(name: str) -> Any:
    module = importlib.import_module(f"{__name__}.joint")
    try:
        return getattr(module, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
