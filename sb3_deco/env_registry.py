"""Names of envs for the command line, found through the ``sb3_deco.envs`` entry points.

A package registers its ParallelEnv factories in its own ``pyproject.toml``, and ``sb3-deco train --env NAME``
finds them once it is installed::

    [project.entry-points."sb3_deco.envs"]
    my_grid = "my_package.grid:parallel_env"

sb3_deco registers its own test beds this way (``spread``, ``random_mdp``, ...). Anything else is reachable as
``--env module:factory``.
"""

from __future__ import annotations

from importlib.metadata import entry_points

#: The entry-point group that names envs.
ENTRY_POINT_GROUP = "sb3_deco.envs"
#: Env modules that were renamed: a run configuration written before the rename names the old module.
RENAMED_MODULES = {"envs": "sb3_deco_envs"}


def registered_envs() -> dict[str, str]:
    """:return: env name -> ``module:factory``, for every installed package's ``sb3_deco.envs`` entry points"""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def current_module(module: str) -> str:
    """:return: ``module`` under its current name (``envs.spread`` was renamed ``sb3_deco_envs.spread``)"""
    top, dot, rest = module.partition(".")
    return RENAMED_MODULES.get(top, top) + dot + rest
