"""The shared machinery of the algorithms, by concern.

- :mod:`sb3_deco.common.team`: ``DecoTeam``, its configuration, training loop, records, saving and loading;
- :mod:`sb3_deco.common.agent`: the per-agent SB3 learner, its set-up, update, buffers, policies and critics;
- :mod:`sb3_deco.common.estimation`: the team-reward estimator, its fits and its consensus vector;
- :mod:`sb3_deco.common.consensus`: the weight matrices, the mixing rule and the transports;
- :mod:`sb3_deco.common.vec_env`: the joint env over ParallelEnv copies, batched envs and the per-agent views;
- :mod:`sb3_deco.common.utils` and :mod:`sb3_deco.common.param_checks`: small helpers and range checks.

The modules lived flat in this folder before. Their old names still import, as the same module objects: teams
saved before the move name ``sb3_deco.common.policies`` and ``sb3_deco.common.buffers`` in their pickled data. A
finder resolves an old name when it is asked for, and imports nothing before.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from collections.abc import Callable
from types import ModuleType
from typing import Any

#: Old flat module name -> its module now, under ``sb3_deco.common``.
MOVED_MODULES = {
    "agent_rng": "agent.rng",
    "agent_setup": "agent.setup",
    "agent_update": "agent.update",
    "agent_vec_env": "vec_env.agent_view",
    "atomic_folder": "team.atomic_folder",
    "base_algorithm": "agent.base_algorithm",
    "batched_env": "vec_env.batched",
    "buffers": "agent.buffers",
    "callbacks": "team.callbacks",
    "communicators": "consensus.communicators",
    "consensus_config": "consensus.config",
    "critics": "agent.critics",
    "distributed": "consensus.distributed",
    "distributed_team": "team.distributed",
    "distributions": "agent.distributions",
    "divergence": "agent.divergence",
    "env_resolution": "vec_env.resolution",
    "estimator_config": "estimation.config",
    "evaluation": "team.evaluation",
    "learner": "agent.learner",
    "linear_features": "estimation.linear_features",
    "load_checks": "agent.load_checks",
    "losses": "agent.losses",
    "memory": "team.memory",
    "normalization": "agent.normalization",
    "persistence": "team.persistence",
    "policies": "agent.policies",
    "reward_estimators": "estimation.networks",
    "stacked_estimation": "team.fits",
    "stacked_update": "agent.stacked_update",
    "subproc_vec_env": "vec_env.subproc",
    "team_acting": "team.acting",
    "team_builder": "team.builder",
    "team_callback": "team.callback",
    "team_config": "team.config",
    "team_loop": "team.loop",
    "team_monitor": "team.monitor",
    "torch_layers": "agent.torch_layers",
    "update_loop": "agent.update_loop",
}


class _MovedModuleLoader(importlib.abc.Loader):
    """Hands out the module at its new name under the old one (the same object: no second copy)."""

    def __init__(self, target: str) -> None:
        self.target = target

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return importlib.import_module(self.target)

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run: the module was executed under its new name."""


class _MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds ``sb3_deco.common.<old name>`` for the modules of :data:`MOVED_MODULES`."""

    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        prefix, _, name = fullname.rpartition(".")
        if prefix != __name__ or name not in MOVED_MODULES:
            return None
        return importlib.machinery.ModuleSpec(fullname, _MovedModuleLoader(f"{__name__}.{MOVED_MODULES[name]}"))


if not any(isinstance(finder, _MovedModuleFinder) for finder in sys.meta_path):
    sys.meta_path.append(_MovedModuleFinder())


def names_from(package: str, module: str) -> Callable[[str], Any]:
    """
    :param package: a folder's package (``__name__`` of its ``__init__``)
    :param module: the folder's module that was once the package's flat module of the same name
    :return: the package's module-level ``__getattr__``: a name it does not hold is looked up in ``module``,
        imported when first asked for, so ``from sb3_deco.common.team import DecoTeam`` keeps working
    """

    def __getattr__(name: str) -> Any:
        found = importlib.import_module(f"{package}.{module}")
        try:
            return getattr(found, name)
        except AttributeError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None

    return __getattr__
