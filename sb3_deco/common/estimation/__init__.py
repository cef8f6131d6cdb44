"""The team-reward estimator: its networks, its fit (alone or stacked) and its consensus vector.

Before the move into folders,
``sb3_deco.common.estimation`` was one module, now :mod:`sb3_deco.common.estimation.estimator`; its
names still resolve from here (``from sb3_deco.common.estimation import Estimator``), imported when first asked for.
"""

from __future__ import annotations

import importlib
from typing import Any


def __getattr__(name: str) -> Any:
    module = importlib.import_module(f"{__name__}.estimator")
    try:
        return getattr(module, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
