"""The team: ``DecoTeam``, its config, training loop, records, saving and loading, and the split team.

Before the move into folders,
``sb3_deco.common.team`` was one module, now :mod:`sb3_deco.common.team.team`; its
names still resolve from here (``from sb3_deco.common.team import DecoTeam``), imported when first asked for.
"""

from __future__ import annotations

import importlib
from typing import Any


def __getattr__(name: str) -> Any:
    module = importlib.import_module(f"{__name__}.team")
    try:
        return getattr(module, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
