"""``TeamConfig``: the options of a team, in one place, and how a team's keywords become its configs.

A team's own options (everything that is not the algorithm's, the env, the graph or the consensus's) live here:
a user passes one to :class:`~sb3_deco.common.team.team.DecoTeam` (``config=``, or a dict), :meth:`DecoTeam.load`
rebuilds one from ``team.json``, the team split over processes and the command line pass one on. The options that
are saved are written to ``team.json`` under the same names (:meth:`TeamConfig.saved`). :func:`resolve_options`
merges a config with the flat keywords that stay (:data:`FLAT_FIELDS`) and the old ones that still work with a
``DeprecationWarning`` (:data:`DEPRECATED_KEYWORDS`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, MutableMapping
from dataclasses import Field, dataclass, fields
from typing import Any

from sb3_deco.common.consensus.config import ConsensusConfig
from sb3_deco.common.param_checks import check_team_numbers
from sb3_deco.common.vec_env.resolution import check_n_envs

#: How the agents draw their random numbers (``DecoTeam(rng_streams=...)``).
RNG_STREAMS = ("global", "agent")
#: ``DecoTeam(memory_limit=...)``'s default, in GiB.
DEFAULT_MEMORY_LIMIT = 8.0
#: The options ``team.json`` records, by their names there.
SAVED_FIELDS = ("n_envs", "seed", "verbose", "rng_streams", "estimator_kappa", "stack_agents")
#: The saved options that define the trained team: :meth:`DecoTeam.load` takes them from ``team.json`` only.
LOAD_FIXED_FIELDS = ("seed", "rng_streams", "estimator_kappa", "stack_agents")
#: The team options that stay flat keywords of the team's constructor and ``load``, spelled as SB3's algorithms
#: (``seed``, ``verbose``, ``tensorboard_log``) and ``make_vec_env`` (``n_envs``) spell them.
FLAT_FIELDS = ("n_envs", "seed", "verbose", "tensorboard_log")
#: The old flat keywords of the team's other options: they still work, with a ``DeprecationWarning``.
DEPRECATED_KEYWORDS = (
    "monitor_dir",
    "torch_threads",
    "env_workers",
    "rng_streams",
    "estimator_kappa",
    "stack_agents",
    "memory_limit",
)
#: The old keyword of the consensus options (a dict of :class:`ConsensusConfig`'s fields).
OLD_CONSENSUS_KEYWORD = "consensus_kwargs"
#: The sections of a hyperparameter file (``sb3-deco train --hyperparams``) that are team keywords: section ->
#: keyword. A file's ``estimator:`` section is the algorithm's ``estimator`` keyword, passed on as it is.
HYPERPARAM_SECTIONS = {"team": "config", "consensus": "consensus"}


def team_keywords(params: dict[str, Any]) -> dict[str, Any]:
    """:return: the keywords of a team's constructor for hyperparameters as a file gives them (``team:`` is
    ``config=``)"""
    return {HYPERPARAM_SECTIONS.get(key, key): value for key, value in params.items()}


def check_rng_streams(rng_streams: str) -> str:
    """:raises ValueError: unless ``rng_streams`` is one of :data:`RNG_STREAMS`"""
    if rng_streams not in RNG_STREAMS:
        raise ValueError(f"rng_streams must be one of {RNG_STREAMS}, got {rng_streams!r}")
    return rng_streams


def check_kappa(kappa: Any) -> Any:
    """:return: ``kappa``, as given :raises ValueError: unless it is None or an integer >= 0"""
    if kappa is not None and (int(kappa) != kappa or kappa < 0):
        raise ValueError(f"estimator_kappa must be None or an integer >= 0, got {kappa!r}")
    return kappa


@dataclass
class TeamConfig:
    """
    The options of a team other than the algorithm's and the consensus's (:class:`ConsensusConfig`):
    ``DecoTeam(QDeco, env, graph, config=TeamConfig(n_envs=8, torch_threads=None))``, or the same as a dict.
    ``n_envs``, ``seed``, ``verbose`` and ``tensorboard_log`` may be given as flat keywords of the team instead.

    :param n_envs: number of env copies stepped together
    :param seed: agent ``i``'s networks get ``seed + i``; env copy ``k`` is first reset with ``seed + k``; the
        reward estimators of all agents share one initial value drawn from ``seed``
    :param verbose: 1 prints one team summary per log interval
    :param tensorboard_log: folder for TensorBoard: one run folder holds one sub-folder per agent and ``team``
    :param monitor_dir: folder of the team monitor CSV (defaults to the TensorBoard run folder, if any)
    :param torch_threads: torch's thread count while ``learn`` runs (restored afterwards); ``None`` leaves
        torch's own. One thread is the default because these networks are small: on a 2-core machine torch's
        own two threads made ``learn`` 3–18 % faster for a run alone and 13–46× slower beside a second run
        (``examples/thread_study.py``)
    :param env_workers: step the ``n_envs`` ParallelEnv copies in this many worker processes
        (:class:`~sb3_deco.common.vec_env.subproc.SubprocJointVecEnv`; same results as in-process). 0 (default)
        steps them in this process. Workers pay where the env's own stepping dominates and cores are free
        (docs/benchmarks.md has the measurements); ignored for batched envs, which step all copies at once
    :param rng_streams: ``"global"`` (default): the agents draw actions, minibatch orders and the estimators'
        shuffles from torch's and numpy's global streams, one after the other, as SB3 models do (the published
        results were made so). ``"agent"``: each agent draws from its own streams, which start where its
        construction (seeded with ``seed + i``) left the global ones, so that no agent's draws depend on another's;
        a team split over processes (:class:`~sb3_deco.common.team.distributed.DistributedDecoTeam`) repeats such a
        run (within 1e-5 where both train agent by agent, ``stack_agents=False``; to rounding where stacked)
    :param estimator_kappa: each agent's team-reward estimator reads its own action and the mean of the actions of
        the agents within ``κ`` hops on the graph, instead of the whole joint action (``estimator_neighbours`` of
        the algorithm): the estimator's size and each agent's cost no longer grow with ``N``. None
        (default) is the paper's joint-action estimator
    :param stack_agents: where the agents are alike (Discrete or bounded Box actions, MLPs, equal settings;
        :mod:`~sb3_deco.common.agent.stacked_update`), act with one batched pass of all actors per joint step, and run
        their actor-critic updates as one stacked update: one batched pass per layer and one optimiser step for
        all. The result equals agent by agent to float32 rounding (a relative 1e-5 after a few updates), not bit
        for bit: batched and per-agent products may take different BLAS kernels. Teams that do not qualify run
        agent by agent (:func:`~sb3_deco.common.agent.stacked_update.stacking_obstacle` says why; ``verbose`` prints it
        once). False always runs agent by agent
    :param memory_limit: the most memory, in GiB, the learners may hold (networks with their optimiser state,
        rollout buffers, reward replays), estimated before it is allocated: building the team, and each ``learn``
        (whose replays grow by its budget), refuse above it with a ``MemoryError`` that names the settings to lower
        (``estimator_buffer_size``, a CNN's ``features_dim``, ``n_steps``, the env's ``state_is_concat_obs``).
        None checks nothing
    """

    n_envs: int = 1
    seed: int | None = None
    verbose: int = 0
    tensorboard_log: str | None = None
    monitor_dir: str | None = None
    torch_threads: int | None = 1
    env_workers: int = 0
    rng_streams: str = "global"
    estimator_kappa: int | None = None
    stack_agents: bool = True
    memory_limit: float | None = DEFAULT_MEMORY_LIMIT

    def __post_init__(self) -> None:
        self.n_envs = check_n_envs(self.n_envs)
        self.rng_streams = check_rng_streams(self.rng_streams)
        self.estimator_kappa = check_kappa(self.estimator_kappa)
        self.stack_agents = bool(self.stack_agents)
        check_team_numbers(self.env_workers, self.torch_threads, self.memory_limit)

    def saved(self) -> dict[str, Any]:
        """:return: the options ``team.json`` records, ``name -> value``"""
        return {name: getattr(self, name) for name in SAVED_FIELDS}

    @classmethod
    def from_saved(cls, meta: dict[str, Any], options: dict[str, Any]) -> TeamConfig:
        """
        :param meta: the contents of a ``team.json``
        :param options: the options given to the load (the saved ``verbose`` and ``n_envs`` among them give way)
        :return: the saved team's configuration
        :raises ValueError: if ``options`` sets one of :data:`LOAD_FIXED_FIELDS`
        """
        fixed = [name for name in LOAD_FIXED_FIELDS if name in options]
        if fixed:
            raise ValueError(
                f"DecoTeam.load: {fixed} are recorded in team.json and define the trained team; "
                "leave them out of config"
            )
        saved = {
            "verbose": int(meta.get("verbose", 0)),
            "rng_streams": meta.get("rng_streams", "global"),
            "estimator_kappa": meta.get("estimator_kappa"),  # a record: each agent's zip holds its neighbours
            "stack_agents": bool(meta.get("stack_agents", True)),
        }
        return cls(**{**saved, **options})


def _is_default(value: Any, field: Field) -> bool:
    """:return: whether ``value`` is ``field``'s default (of its type too: a matrix never equals a rule's name)"""
    # Every field of the configs has a plain default (no default_factory).
    return type(value) is type(field.default) and bool(value == field.default)


def given_options(value: Any, cls: type, argument: str) -> dict[str, Any]:
    """
    :param value: a ``cls`` (a config dataclass), a dict of its fields, or None
    :param cls: :class:`TeamConfig` or :class:`ConsensusConfig`
    :param argument: the keyword ``value`` came as (for the messages)
    :return: the options ``value`` sets, ``name -> value``: a dict's items, an instance's fields off their defaults
    :raises ValueError: for a dict key that is no field
    :raises TypeError: for another type of ``value``
    """
    if value is None:
        return {}
    if isinstance(value, cls):
        return {f.name: getattr(value, f.name) for f in fields(cls) if not _is_default(getattr(value, f.name), f)}
    if not isinstance(value, Mapping):
        raise TypeError(
            f"{argument} must be a {cls.__name__}, a dict of its options or None, got {type(value).__name__}"
        )
    names = [f.name for f in fields(cls)]
    unknown = sorted(str(key) for key in value if key not in names)
    if unknown:
        raise ValueError(f"{argument} has no option(s) {unknown}; {cls.__name__}'s options are {names}")
    return dict(value)


def resolve_options(
    owner: str, config: Any, consensus: Any, flat: dict[str, Any], algo_kwargs: MutableMapping[str, Any]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    Merge a team's configs with its flat keywords; the old flat keywords warn once, naming the new spelling.

    :param owner: the call, for the messages (``DecoTeam``, ``DecoTeam.load`` ...)
    :param config: the ``config`` keyword (a :class:`TeamConfig`, a dict or None)
    :param consensus: the ``consensus`` keyword (a :class:`ConsensusConfig`, a dict or None)
    :param flat: the flat team keywords (:data:`FLAT_FIELDS`); None stands for one not given
    :param algo_kwargs: the call's remaining keywords: the old flat ones (:data:`DEPRECATED_KEYWORDS` and
        ``consensus_kwargs``) are taken out of it
    :return: the team options and the consensus options given, each ``name -> value``
    :raises ValueError: where a flat keyword and a config set the same option, naming both
    """
    team = given_options(config, TeamConfig, "config")
    mixing = given_options(consensus, ConsensusConfig, "consensus")
    old = {name: algo_kwargs.pop(name) for name in DEPRECATED_KEYWORDS if name in algo_kwargs}
    has_old_consensus = OLD_CONSENSUS_KEYWORD in algo_kwargs
    old_consensus = given_options(algo_kwargs.pop(OLD_CONSENSUS_KEYWORD, None), ConsensusConfig, OLD_CONSENSUS_KEYWORD)
    if old or has_old_consensus:
        _warn_flat(owner, old, old_consensus if has_old_consensus else None)
    given = {name: value for name, value in flat.items() if value is not None}
    for name, value in {**given, **old}.items():
        if name in team:
            raise ValueError(
                f"{owner}: {name}={value!r} and config's {name}={team[name]!r} both set {name}; pass it once"
            )
        team[name] = value
    if has_old_consensus:
        if consensus is not None:
            raise ValueError(f"{owner}: consensus_kwargs and consensus both set the consensus options; pass consensus")
        mixing = old_consensus
    return team, mixing


def _warn_flat(owner: str, old: dict[str, Any], old_consensus: dict[str, Any] | None) -> None:
    """One ``DeprecationWarning`` for all the old flat keywords of a call, with their new spelling."""
    names = [*old, *([OLD_CONSENSUS_KEYWORD] if old_consensus is not None else [])]
    new = []
    if old:
        new.append(f"config=TeamConfig({', '.join(f'{name}=...' for name in old)})")
    if old_consensus is not None:
        new.append(f"consensus=ConsensusConfig({', '.join(f'{name}=...' for name in old_consensus)})")
    warnings.warn(
        f"{owner}({', '.join(f'{name}=...' for name in names)}) is deprecated: pass {' and '.join(new)} "
        "(from sb3_deco; a dict of the same keys works too)",
        DeprecationWarning,
        stacklevel=4,  # the user's call: it -> the team's constructor or load -> resolve_options -> here
    )


def config_property(name: str, doc: str) -> property:
    """:return: a read-write attribute of a team that is ``team.config.<name>``"""

    def get(self: Any) -> Any:
        return getattr(self.config, name)

    def set_(self: Any, value: Any) -> None:
        setattr(self.config, name, value)

    # Typed as the field is (e.g. ``int | None``), so that the reference and typing.get_type_hints show it.
    get.__annotations__["return"] = set_.__annotations__["value"] = TeamConfig.__annotations__[name]
    return property(get, set_, doc=doc)
