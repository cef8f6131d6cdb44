"""The team-reward estimator: its networks, its fit (alone or stacked) and its consensus vector.

``sb3_deco.common.estimation`` was one module before the move into folders;
it is :mod:`sb3_deco.common.estimation.estimator` now, and its names still resolve
from here (``from sb3_deco.common.estimation import Estimator``).
"""

from sb3_deco.common import names_from

__getattr__ = names_from(__name__, "estimator")
