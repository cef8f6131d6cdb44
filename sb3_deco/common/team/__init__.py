"""The team: ``DecoTeam``, its config, training loop, records, saving and loading, and the split team.

``sb3_deco.common.team`` was one module before the move into folders; it is :mod:`sb3_deco.common.team.team`
now, and its names still resolve from here (``from sb3_deco.common.team import DecoTeam``).
"""

from sb3_deco.common import names_from

__getattr__ = names_from(__name__, "team")
