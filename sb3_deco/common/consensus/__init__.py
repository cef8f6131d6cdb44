"""Consensus: the weight matrices, the one mixing rule and its round schedule, and the transports.

``sb3_deco.common.consensus`` was one module before the move into folders;
it is :mod:`sb3_deco.common.consensus.manager` now, and its names still resolve
from here (``from sb3_deco.common.consensus import ConsensusManager``).
"""

from sb3_deco.common import names_from

__getattr__ = names_from(__name__, "manager")
