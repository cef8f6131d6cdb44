"""``DecoTeam``: N per-agent SB3 learners stepping one joint env and mixing by consensus.

The team owns its learners, its joint env, its graph and its options (:class:`~sb3_deco.common.team.config.
TeamConfig`); it is built by :mod:`~sb3_deco.common.team.builder`, trains through its
:class:`~sb3_deco.common.team.loop.TeamLoop` (the data flow of the paper's Alg. 1 and 2, batched over a rollout:
docs/algorithms.md) and records through its :class:`~sb3_deco.common.team.monitor.TeamMonitor`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeVar

import networkx as nx
import numpy as np
import torch as th
from pettingzoo import ParallelEnv
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.consensus.config import ConsensusConfig
from sb3_deco.common.consensus.manager import ConsensusManager
from sb3_deco.common.team.acting import act, check_observation, encode, eval_env, fresh_estimator_r2
from sb3_deco.common.team.builder import (
    ClosableTeam,
    JointEnv,
    build_joint_env,
    build_models,
    check_action_spaces,
    close_team,
    link_reward_terms,
    team_agents,
    tie_critics,
)
from sb3_deco.common.team.config import (
    DEFAULT_MEMORY_LIMIT,
    RNG_STREAMS,
    TeamConfig,
    check_rng_streams,
    config_property,
    resolve_options,
)
from sb3_deco.common.team.evaluation import EpisodeStats, run_episodes
from sb3_deco.common.team.loop import TeamLoop
from sb3_deco.common.team.monitor import TeamMonitor
from sb3_deco.common.team.persistence import (
    check_fixed_agents,
    load_agent,
    read_team_file,
    save_team,
    saved_n_envs,
    team_file_header,
)
from sb3_deco.common.vec_env.resolution import EnvSpec, check_graph

__all__ = ["DEFAULT_MEMORY_LIMIT", "RNG_STREAMS", "DecoTeam", "check_rng_streams"]

SelfDecoTeam = TypeVar("SelfDecoTeam", bound="DecoTeam")


class DecoTeam(ClosableTeam):
    """
    A networked team: one SB3-style learner per agent, one joint env, one consensus manager.

    :param algo_class: the per-agent algorithm, e.g. :class:`~sb3_deco.QDeco` or :class:`~sb3_deco.VDeco`
    :param env: a zero-argument factory returning a PettingZoo ``ParallelEnv``, or an instance
        (copies for ``n_envs > 1`` are rebuilt from its EzPickle arguments), or a batched env that steps all its
        copies at once (``is_batched = True``, e.g. :class:`sb3_deco_envs.spread_vec.VectorSpread`; ``n_envs`` is its
        ``num_envs``, and evaluation uses its ``make_parallel_env()``)
    :param graph: the communication graph; nodes are the agent names or ``0..N-1`` in ``possible_agents`` order
    :param n_envs: number of env copies stepped together (None: the config's, 1 by default)
    :param seed: agent ``i``'s networks get ``seed + i``; env copy ``k`` is first reset with ``seed + k``
    :param consensus: how the agents mix their parameters: a :class:`~sb3_deco.ConsensusConfig` or a dict of its
        fields (None: its defaults)
    :param verbose: 1 prints one team summary per log interval (None: the config's, 0 by default)
    :param tensorboard_log: folder for TensorBoard: one run folder holds one sub-folder per agent and ``team``
    :param device: torch device of the agents
    :param config: the team's other options: a :class:`~sb3_deco.TeamConfig` or a dict of its fields
        (``n_envs``, ``seed``, ``verbose``, ``tensorboard_log`` may be set here or flat, not both)
    :param fixed_policies: env agents that are *not* in the team, each with the policy it acts with (a function
        from a batch of its observations to a batch of actions, or anything with SB3's ``predict``, e.g. a trained
        SB3 model). The team (the remaining agents) trains on ``r̄``, the mean of *its* agents' rewards, and the
        graph's nodes are its agents; the others' observations and actions still enter the global state and the
        joint action. This makes competitive tasks usable (e.g. MPE adversaries with a fixed policy).
    :param algo_kwargs: passed to every agent's ``algo_class`` (``policy`` included, default ``"MlpPolicy"``). The
        old flat team keywords (``monitor_dir``, ``torch_threads``, ``env_workers``, ``rng_streams``,
        ``estimator_kappa``, ``stack_agents``, ``memory_limit``; ``consensus_kwargs``) still work, with a
        ``DeprecationWarning``: pass them in ``config`` (``consensus``)
    :raises ValueError: where a flat keyword and ``config`` set the same option, naming both

    The team options are kept in :attr:`config` and the consensus options in :attr:`consensus_config`;
    :class:`~sb3_deco.TeamConfig` says what each does in full.
    """

    #: Whether :meth:`save` writes ``team.json`` and this process the team monitor (in a team split over
    #: processes, one process does).
    writes_team_file = True
    #: Whether the consensus disagreement is logged (it needs every agent's vector, so not per process).
    logs_disagreement = True
    #: The run sub-folder of the team-level TensorBoard scalars.
    team_log_folder = "team"

    n_envs = config_property("n_envs", "Env copies stepped together.")
    seed = config_property("seed", "The team's seed.")
    verbose = config_property("verbose", "1 prints a summary line per log interval.")
    tensorboard_log = config_property("tensorboard_log", "TensorBoard folder of training.")
    monitor_dir = config_property("monitor_dir", "Folder of the team monitor CSV.")
    torch_threads = config_property("torch_threads", "torch's thread count while learn() runs.")
    rng_streams = config_property("rng_streams", "``global`` or ``agent`` random streams.")
    estimator_kappa = config_property("estimator_kappa", "The estimators' neighbourhood in hops (None: all).")
    stack_agents = config_property("stack_agents", "Run alike agents as one stacked update.")
    memory_limit = config_property("memory_limit", "GiB the learners may hold (None: unchecked).")

    def __init__(
        self,
        algo_class: type[DecoOnPolicyAlgorithm],
        env: EnvSpec,
        graph: nx.Graph,
        n_envs: int | None = None,
        seed: int | None = None,
        consensus: ConsensusConfig | dict[str, Any] | None = None,
        verbose: int | None = None,
        tensorboard_log: str | None = None,
        device: th.device | str = "auto",
        *,
        config: TeamConfig | dict[str, Any] | None = None,
        fixed_policies: dict[str, Any] | None = None,
        **algo_kwargs: Any,
    ):
        flat = {"n_envs": n_envs, "seed": seed, "verbose": verbose, "tensorboard_log": tensorboard_log}
        team, mixing = resolve_options(type(self).__name__, config, consensus, flat, algo_kwargs)
        self._setup(algo_class, env, graph, TeamConfig(**team), ConsensusConfig(**mixing), fixed_policies)
        self.models = self._build_models(self._local_agents(), device, algo_kwargs)

    # ------------------------------------------------------------------ building (sb3_deco.common.team.builder)
    def _setup(
        self,
        algo_class: type[DecoOnPolicyAlgorithm],
        env: EnvSpec,
        graph: nx.Graph,
        config: TeamConfig,
        consensus: ConsensusConfig,
        fixed_policies: dict[str, Any] | None,
        expected_agents: list[str] | None = None,
    ) -> None:
        """Everything but the learners: the joint env, the team's agents, the graph and consensus, the loop."""
        if not (isinstance(algo_class, type) and issubclass(algo_class, DecoOnPolicyAlgorithm)):
            raise ValueError(f"algo_class must be a Deco algorithm class such as QDeco, got {algo_class!r}")
        self.algo_class = algo_class
        self.config = config
        #: The consensus options (:attr:`consensus` is the manager built from them).
        self.consensus_config = consensus
        parts = build_joint_env(env, config.n_envs, config.env_workers)
        config.n_envs = parts.n_envs
        self.joint_env: JointEnv = parts.joint_env
        self._factory, self._instance = parts.factory, parts.instance
        #: every agent of the env, in ``possible_agents`` order; the team's own learners are :attr:`agents`
        self.env_agents: list[str] = list(self.joint_env.agents)
        self.fixed_policies = dict(fixed_policies or {})
        self.agents, self._env_index = team_agents(self.env_agents, self.fixed_policies, expected_agents)
        self.joint_env.team_indices = [self._env_index[a] for a in self.agents]
        # Validate the graph before any network is built, so bad input fails fast.
        check_graph(graph, len(self.agents))
        check_action_spaces(algo_class, self.joint_env, {a: self._env_index[a] for a in self.agents})
        self.consensus = self._make_consensus(graph)
        #: The graph on team indices 0..N-1 (as consensus reads it).
        self.team_graph: nx.Graph = ConsensusManager._relabel(graph, self.agents)
        self.monitor = TeamMonitor(config.n_envs, len(self._local_agents()))
        self.loop = TeamLoop(self)

    def _make_consensus(self, graph: nx.Graph) -> ConsensusManager:
        """:return: the consensus over ``graph`` (a team split over processes makes a distributed one)"""
        return ConsensusManager(graph, self.agents, seed=self.seed, **self.consensus_config.manager_kwargs())

    def _local_agents(self) -> list[str]:
        """:return: the learners this process holds (all of them; a split team holds its rank's)"""
        return list(self.agents)

    def _build_models(
        self, agents: list[str], device: th.device | str, algo_kwargs: dict[str, Any]
    ) -> dict[str, DecoOnPolicyAlgorithm]:
        models = build_models(
            self.algo_class,
            self.joint_env,
            self.agents,
            self._env_index,
            self.team_graph,
            agents,
            self.config,
            device,
            algo_kwargs,
        )
        tie_critics(self.algo_class, models)
        link_reward_terms(models)
        return models

    # ------------------------------------------------------------------ accessors
    @property
    def reads_next_joint_action(self) -> bool:
        """Whether the bootstraps read a joint action drawn at the next state (joint critics, ``"estimate"`` Q)."""
        return any(model.reads_next_joint_action for model in self.models.values())

    @property
    def num_timesteps(self) -> int:
        """Joint env steps taken so far (each agent's ``num_timesteps``)."""
        return next(iter(self.models.values())).num_timesteps

    @property
    def logger(self) -> Logger:
        """The team-level logger (``team/`` and ``time/`` scalars; TensorBoard's ``team`` folder)."""
        return self.monitor.logger

    @property
    def ep_info_buffer(self) -> Any:
        """The last 100 team episodes: ``r`` (team return), ``l``, ``t``, ``score``."""
        return self.monitor.ep_info_buffer

    @property
    def last_metrics(self) -> dict[str, float]:
        """What the last log dump recorded."""
        return self.monitor.last_metrics

    def _model_env_indices(self) -> list[int]:
        """:return: the env index of each of this process's learners, in :attr:`models` order"""
        return [self._env_index[a] for a in self.models]

    def _all_actions(self, own: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """
        :param own: this process's learners -> executed actions
        :return: every learner's executed actions (a team split over processes exchanges them here)
        """
        return own

    # ------------------------------------------------------------------ callbacks and logging
    def _run_dir(self, tb_log_name: str, reset_num_timesteps: bool) -> str:
        """:return: the TensorBoard run folder, numbered as SB3 numbers its runs"""
        assert self.tensorboard_log is not None
        return TeamMonitor.numbered_run_dir(self.tensorboard_log, tb_log_name, reset_num_timesteps)

    def _configure_logging(self, tb_log_name: str, reset_num_timesteps: bool) -> None:
        run_dir = None if self.tensorboard_log is None else self._run_dir(tb_log_name, reset_num_timesteps)
        header = {"env_id": self.algo_class.__name__, "agents": self.agents} if self.writes_team_file else None
        self.monitor.configure(
            self.models, run_dir, self.team_log_folder, self.monitor_dir or run_dir, reset_num_timesteps, header
        )

    def close(self) -> None:
        """Close the env copies, their workers and the monitor, free the buffers (``with DecoTeam(...)`` too)."""
        close_team(self)

    # ------------------------------------------------------------------ learning (sb3_deco.common.team.loop)
    def learn(
        self: SelfDecoTeam,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDecoTeam:
        """
        Train every agent for ``total_timesteps`` joint env steps.

        :param total_timesteps: joint env steps (one step of one env copy, all agents acting)
        :param callback: an SB3 callback, a function, or a list; each agent gets its own copy (agent 0 the
            original). One that returns False stops the whole team at the same step. Team-level callbacks
            (:mod:`~sb3_deco.common.team.callbacks`) in the list run once for the team, after every rollout's update.
        :param log_interval: rollouts between two log dumps
        :param tb_log_name: name of the TensorBoard run (the algorithm's name by default)
        :param reset_num_timesteps: start the step counters (and episodes) afresh; False after ``load`` continues
            them, with the schedules, as SB3 does (``total_timesteps`` then counts the steps still to run)
        :param progress_bar: show one progress bar for the team (needs tqdm and rich)
        :return: the team
        """
        # torch's thread count only for the duration of learn() (see torch_threads), restored afterwards.
        previous = th.get_num_threads()
        if self.torch_threads is not None:
            th.set_num_threads(self.torch_threads)
        try:
            self.loop.learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
        finally:
            th.set_num_threads(previous)
        return self

    # ------------------------------------------------------------------ acting and evaluation
    def predict(
        self,
        observation: dict[str, Any],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        partial: bool = False,
    ) -> tuple[dict[str, np.ndarray], Any]:
        """
        Every agent acts on its own observation (decentralised execution).

        :param observation: agent -> observation as the env gives it, for one env or batched ``(n, *obs_shape)``;
            agents with a fixed policy act too
        :param state: unused (no recurrent policies), returned as is
        :param episode_start: unused
        :param deterministic: take each policy's mode instead of sampling
        :param partial: act for the agents present only (a PettingZoo env drops those that left the episode)
        :return: agent -> action (or batch of actions), and ``state``
        :raises ValueError: for a missing or unknown agent, or an observation of the wrong shape, named
        """
        check_observation(self, observation, partial)
        encoded = {
            a: encode(self.joint_env.raw_observation_spaces[self._env_index[a]], o) for a, o in observation.items()
        }
        return self._act(encoded, deterministic), state

    def _act(self, observation: dict[str, Any], deterministic: bool) -> dict[str, np.ndarray]:
        # On observations as the models see them (JointVecEnv's, or predict's after encoding).
        return act(self, observation, deterministic)

    def _eval_env(self) -> ParallelEnv:
        """:return: a fresh env for evaluation (the training env itself for an instance that cannot be copied)"""
        return eval_env(self._factory, self._instance)

    def evaluate(
        self,
        n_episodes: int = 100,
        deterministic: bool = True,
        seed: int | None = None,
        return_episode_rewards: bool = False,
    ) -> tuple[float, float] | np.ndarray:
        """
        Team return ``Σ_t r̄_t`` (``r̄`` the mean of the agents' rewards) over whole episodes on a fresh env.
        :meth:`evaluate_episodes` also gives the env's own score and its numeric infos.

        :param n_episodes: number of episodes
        :param deterministic: act with each policy's mode
        :param seed: episode ``k`` is reset with ``seed + k``: the same seeds every time, for paired comparisons
        :param return_episode_rewards: return the per-episode team returns instead of mean and std
        :return: ``(mean, std)`` of the team return, or the array of returns
        """
        returns = self.evaluate_episodes(n_episodes, deterministic, seed).returns
        if return_episode_rewards:
            return returns
        return float(np.mean(returns)), float(np.std(returns))

    def evaluate_episodes(
        self,
        n_episodes: int = 100,
        deterministic: bool = True,
        seed: int | None = None,
        info_keys: Sequence[str] | None = None,
    ) -> EpisodeStats:
        """
        Per-episode team returns ``Σ_t r̄_t``, the env's own score (``info["team_reward"]`` where reported, e.g.
        Spread's coverage objective) and numeric infos.

        :param n_episodes: number of episodes
        :param deterministic: act with each policy's mode
        :param seed: episode ``k`` is reset with ``seed + k``
        :param info_keys: the numeric infos to record (None: those the env declares in its ``info_keys``,
            e.g. Spread's ``occupied_landmarks`` and ``collisions``)
        :return: the statistics (:class:`~sb3_deco.common.team.evaluation.EpisodeStats`)
        """
        env = self._eval_env()
        # An env whose agents leave mid-episode gives only the live agents' observations.
        policy = lambda obs: self.predict(obs, deterministic=deterministic, partial=True)[0]  # noqa: E731
        stats = run_episodes(env, policy, n_episodes, seed, info_keys=info_keys, team_agents=self.agents)
        if self._factory is None:
            # The training env itself was used: the next learn() must start a fresh episode.
            self.loop.obs = None
        return stats

    def estimator_r2(
        self, n_steps: int = 3000, seed: int | None = None, deterministic: bool = False
    ) -> dict[str, float]:
        """
        How well each agent's ``R(s, a; λ^i)`` predicts the team reward ``r̄`` on fresh steps of the current policies.

        :param n_steps: joint env steps to collect (on a fresh env)
        :param seed: reset seed of the fresh env
        :param deterministic: act with the policies' modes (training samples, so False by default)
        :return: agent -> coefficient of determination ``R² = 1 − MSE / Var(r̄)``
        """
        if not self.algo_class.uses_reward_estimator:
            raise ValueError(f"{self.algo_class.__name__} has no reward estimator")
        scores = fresh_estimator_r2(self, n_steps, seed, deterministic)
        if self._factory is None:
            self.loop.obs = None  # the training env itself was stepped: the next learn() starts a fresh episode
        return scores

    # ------------------------------------------------------------------ persistence (sb3_deco.common.team.persistence)
    def save(self, path: str, include_replay: bool = False) -> None:
        """
        Write ``<agent>.zip`` (a plain SB3 model file) for each agent and ``team.json`` in folder ``path``,
        atomically: ``path`` holds the complete previous save or the complete new one, whatever happens
        (:mod:`~sb3_deco.common.team.persistence`).

        :param path: the folder (created if needed, replaced as a whole); a path ending in ``.zip``, naming a file,
            or a folder holding other files than a saved team's is refused before anything is written
        :param include_replay: also write each agent's reward replay (``<agent>.replay.pt``), so that a reloaded
            team's estimators fit on the same samples as an uninterrupted run
        :raises OSError: on one line naming ``path`` if writing failed (e.g. a full disk); the previous save stays
        """
        save_team(self.models, path, include_replay, self._team_file_data() if self.writes_team_file else None)

    def _team_file_data(self) -> dict[str, Any]:
        """:return: what ``team.json`` holds: the agents, graph, consensus settings and state, spaces, step count"""
        return {
            **team_file_header(self.algo_class),
            "agents": self.agents,
            "fixed_agents": sorted(self.fixed_policies),
            "graph_edges": [list(e) for e in self.consensus.edges()],
            "consensus": self.consensus.config(),
            # The edge-drop draws go on where they stopped after a reload.
            "consensus_rng_state": self.consensus.rng_state(),
            **self.config.saved(),  # n_envs, seed, verbose, rng_streams, estimator_kappa, stack_agents
            "num_timesteps": self.num_timesteps,
            "observation_spaces": [repr(sp) for sp in self.joint_env.observation_spaces],
            "action_spaces": [repr(sp) for sp in self.joint_env.action_spaces],
            "state_dim": self.joint_env.state_dim,
        }

    @classmethod
    def load(
        cls,
        path: str,
        env: EnvSpec,
        n_envs: int | None = None,
        device: th.device | str = "auto",
        verbose: int | None = None,
        tensorboard_log: str | None = None,
        *,
        config: TeamConfig | dict[str, Any] | None = None,
        consensus: ConsensusConfig | dict[str, Any] | None = None,
        fixed_policies: dict[str, Any] | None = None,
        algo_class: type[DecoOnPolicyAlgorithm] | None = None,
        safe: bool = False,
        **kwargs: Any,
    ) -> DecoTeam:
        """
        Rebuild a saved team on ``env``, checking agents and spaces against it.

        :param path: the folder written by :meth:`save`, or a checkpoint folder of
            :class:`~sb3_deco.common.team.callbacks.TeamCheckpointCallback` (its latest complete version is loaded)
        :param env: a zero-argument factory or a ParallelEnv instance, as for the constructor
        :param n_envs: number of env copies (the saved number when None)
        :param device: torch device
        :param verbose: verbosity of further training (None: the saved team's)
        :param tensorboard_log: TensorBoard folder of further training
        :param config: options of further training (``monitor_dir``, ``torch_threads``, ``env_workers``,
            ``memory_limit`` ...), as for the constructor; those that define the trained team (``seed``,
            ``rng_streams``, ``estimator_kappa``, ``stack_agents``) come from ``team.json`` and are refused here
        :param consensus: consensus options that replace the saved ones (e.g. ``{"rounds": 10}``)
        :param fixed_policies: the policies of the agents outside the team, as for the constructor (not saved)
        :param algo_class: the algorithm class, for a subclass defined outside ``sb3_deco`` (``team.json`` only
            names it, and only sb3_deco's own classes are imported from that name)
        :param safe: unpickle nothing from the agent zips (:mod:`~sb3_deco.common.team.persistence`); files holding
            pickled objects that cannot be rebuilt are refused with ``UnsafeModelFileError``
        :param kwargs: the old flat keywords ``monitor_dir``, ``torch_threads``, ``env_workers``, ``memory_limit``,
            with a ``DeprecationWarning`` (pass them in ``config``)
        :return: the team
        :raises ValueError: on a corrupted or mismatched save
        """
        flat = {"n_envs": n_envs, "verbose": verbose, "tensorboard_log": tensorboard_log}
        options, mixing = resolve_options(f"{cls.__name__}.load", config, consensus, flat, kwargs)
        if kwargs:
            raise TypeError(f"{cls.__name__}.load() got unexpected keyword argument(s) {sorted(kwargs)}")
        saved = read_team_file(path, algo_class)
        meta = saved.meta
        options["n_envs"] = saved_n_envs(meta, env, options.get("n_envs"))
        check_fixed_agents(meta, fixed_policies)
        team_config = TeamConfig.from_saved(meta, options)
        team_config.seed = saved.consensus_seed  # the manager's seed; the team's own is set below
        team = cls.__new__(cls)
        consensus_config = ConsensusConfig(**{**saved.consensus_kwargs, **mixing})
        team._setup(saved.algo_class, env, saved.graph, team_config, consensus_config, fixed_policies, saved.agents)
        if meta.get("consensus_rng_state") is not None:
            team.consensus.set_rng_state(meta["consensus_rng_state"])
        team.seed = meta.get("seed")
        team.models = {
            agent: load_agent(
                team.joint_env,
                team._env_index[agent],
                saved.algo_class,
                saved.path,
                agent,
                device,
                safe,
                team.rng_streams,
            )
            for agent in team.agents
        }
        tie_critics(saved.algo_class, team.models)
        link_reward_terms(team.models)
        return team
