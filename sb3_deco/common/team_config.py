"""``TeamConfig``: the options of a team, in one place.

A team's own options (everything that is not the algorithm's, the env or the graph) live here: the constructor of
:class:`~sb3_deco.common.team.DecoTeam` fills one, :meth:`DecoTeam.load` rebuilds one from ``team.json``, the
team split over processes and the command line pass one on. The options that are saved are written to
``team.json`` under the same names (:meth:`TeamConfig.saved`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from sb3_deco.common.env_resolution import check_n_envs
from sb3_deco.common.param_checks import check_team_numbers

#: How the agents draw their random numbers (``DecoTeam(rng_streams=...)``).
RNG_STREAMS = ("global", "agent")
#: ``DecoTeam(memory_limit=...)``'s default, in GiB.
DEFAULT_MEMORY_LIMIT = 8.0
#: The options ``team.json`` records, by their names there.
SAVED_FIELDS = ("n_envs", "seed", "verbose", "rng_streams", "estimator_kappa", "stack_agents")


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
    The options of a team: :class:`~sb3_deco.common.team.DecoTeam`'s keywords other than the algorithm, the env,
    the graph, the device, the fixed policies and the algorithm's own.

    :param n_envs: number of env copies stepped together
    :param seed: agent ``i``'s networks get ``seed + i``; env copy ``k`` is first reset with ``seed + k``; the
        reward estimators of all agents share one initial value drawn from ``seed``
    :param consensus_kwargs: options of :class:`~sb3_deco.common.consensus.ConsensusManager`
        (``weights``, ``rounds``, ``edge_drop_prob``, ``allow_disconnected``, ...)
    :param verbose: 1 prints one team summary per log interval
    :param tensorboard_log: folder for TensorBoard: one run folder holds one sub-folder per agent and ``team``
    :param monitor_dir: folder of the team monitor CSV (defaults to the TensorBoard run folder, if any)
    :param torch_threads: torch's thread count while ``learn`` runs (restored afterwards); ``None`` leaves
        torch's own. One thread is the default because these networks are small: on a 2-core machine torch's
        own two threads made ``learn`` 3–18 % faster for a run alone and 13–46× slower beside a second run
        (``examples/thread_study.py``)
    :param env_workers: step the ``n_envs`` ParallelEnv copies in this many worker processes
        (:class:`~sb3_deco.common.subproc_vec_env.SubprocJointVecEnv`; same results as in-process). 0 (default)
        steps them in this process. Workers pay where the env's own stepping dominates and cores are free
        (docs/benchmarks.md has the measurements); ignored for batched envs, which step all copies at once
    :param rng_streams: ``"global"`` (default): the agents draw actions, minibatch orders and the estimators'
        shuffles from torch's and numpy's global streams, one after the other, as SB3 models do (the published
        results were made so). ``"agent"``: each agent draws from its own streams, which start where its
        construction (seeded with ``seed + i``) left the global ones, so that no agent's draws depend on another's;
        a team split over processes (:class:`~sb3_deco.common.distributed_team.DistributedDecoTeam`) repeats such a
        run (within 1e-5 where both train agent by agent, ``stack_agents=False``; to rounding where stacked)
    :param estimator_kappa: each agent's team-reward estimator reads its own action and the mean of the actions of
        the agents within ``κ`` hops on the graph, instead of the whole joint action (``estimator_neighbours`` of
        the algorithm): the estimator's size and each agent's cost no longer grow with ``N``. None
        (default) is the paper's joint-action estimator
    :param stack_agents: where the agents are alike (Discrete or bounded Box actions, MLPs, equal settings;
        :mod:`~sb3_deco.common.stacked_update`), act with one batched pass of all actors per joint step, and run
        their actor-critic updates as one stacked update: one batched pass per layer and one optimiser step for
        all. The result equals agent by agent to float32 rounding (a relative 1e-5 after a few updates), not bit
        for bit: batched and per-agent products may take different BLAS kernels. Teams that do not qualify run
        agent by agent (:func:`~sb3_deco.common.stacked_update.stacking_obstacle` says why; ``verbose`` prints it once).
        False always runs agent by agent
    :param memory_limit: the most memory, in GiB, the learners may hold (networks with their optimiser state,
        rollout buffers, reward replays), estimated before it is allocated: building the team, and each ``learn``
        (whose replays grow by its budget), refuse above it with a ``MemoryError`` that names the settings to lower
        (``estimator_buffer_size``, a CNN's ``features_dim``, ``n_steps``, the env's ``state_is_concat_obs``).
        None checks nothing
    """

    n_envs: int = 1
    seed: int | None = None
    consensus_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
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
        self.consensus_kwargs = dict(self.consensus_kwargs or {})
        self.rng_streams = check_rng_streams(self.rng_streams)
        self.estimator_kappa = check_kappa(self.estimator_kappa)
        self.stack_agents = bool(self.stack_agents)
        check_team_numbers(self.env_workers, self.torch_threads, self.memory_limit)

    def saved(self) -> dict[str, Any]:
        """:return: the options ``team.json`` records, ``name -> value``"""
        return {name: getattr(self, name) for name in SAVED_FIELDS}

    @classmethod
    def from_saved(cls, meta: dict[str, Any], verbose: int | None, **options: Any) -> TeamConfig:
        """
        :param meta: the contents of a ``team.json``
        :param verbose: the verbosity of further training (None: the saved one)
        :param options: the other options, given to the load (they are not saved, or the load overrides them)
        :return: the saved team's configuration
        """
        return cls(
            verbose=int(meta.get("verbose", 0)) if verbose is None else verbose,
            rng_streams=meta.get("rng_streams", "global"),
            estimator_kappa=meta.get("estimator_kappa"),  # a record: each agent's zip holds its neighbours
            stack_agents=bool(meta.get("stack_agents", True)),
            **options,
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
