"""Consensus: the weight matrices, the one mixing rule and its round schedule, and the transports.

Before the move into folders,
``sb3_deco.common.consensus`` was one module, now :mod:`sb3_deco.common.consensus.manager`; its
names still resolve from here (``from sb3_deco.common.consensus import ConsensusManager``), imported when first asked
for.
"""

from __future__ import annotations

import importlib
from typing import Any


def __getattr__(name: str) -> Any:
    module = importlib.import_module(f"{__name__}.manager")
    try:
        return getattr(module, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
