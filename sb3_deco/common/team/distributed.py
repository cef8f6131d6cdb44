"""A team whose agents live in several processes, on ``torch.distributed``.

**Design: replicated seeded envs, joint action exchanged each step.** Every rank holds a full copy of the joint env
(the same ``n_envs`` copies, reset with the same seeds) and the learners of its own agents only (agent ``i`` on rank
``owners[i]``, default ``i % world_size``). At every joint step each rank samples its agents' actions and sends them
to every other rank; with all the actions, every replica takes the same step and sees the same observations, so
each agent trains on exactly what it would see in one process. Between rollouts, consensus runs on
:class:`~sb3_deco.common.consensus.distributed.DistributedConsensus`: parameter vectors cross graph edges only.

What crosses the network, per rollout of ``n_steps`` steps of ``n_envs`` copies:

- actions: each rank sends ``n_steps · n_envs · Σ_{its agents} d_i`` float64 values to each other rank (``d_i`` is
  1 for a Discrete agent, the action size for Box); for the joint critics one more step's worth at each rollout's
  end and at every truncation;
- consensus: ``rounds`` messages of one parameter vector (and one float) per live edge and direction.

Rewards never cross: each replica computes every reward, but an agent's learner reads only its own (and the team's
average only for logging, as in one process). The price of replication is that every rank steps the whole env.

**Randomness.** Every agent draws from its own streams (``rng_streams="agent"`` of
:class:`~sb3_deco.common.team.team.DecoTeam`), so a split run repeats the in-process run with ``rng_streams="agent"``
(parameters within 1e-5, tested with 2 and 4 ranks). Fixed policies (``fixed_policies``) run on every rank and must
be deterministic.

**Faults.** A rank whose process is gone, or whose heartbeat stops for ``timeout`` seconds, is found by the action
exchange or by consensus; a rank that is only slow keeps beating and is waited for
(:mod:`~sb3_deco.common.consensus.distributed`). ``on_peer_failure="raise"`` stops with
:class:`~sb3_deco.common.consensus.distributed.PeerFailureError` naming the rank and its agents. ``"drop"`` removes its
agents from the graph (the survivors' Metropolis weights stay doubly stochastic on the live graph), logs it, and goes
on. **A
dead learner's agent stays in the env and takes the null action** (0 for Discrete and MultiDiscrete, 0 clipped into the
bounds for Box, 0 for MultiBinary) from that step on: there is no one left to choose its actions, and its policy's
parameters never left its process. If a rank dies in the middle of an exchange, the survivors may see its last actions
one step apart, and their replicas then differ from that step on; each goes on training on its own consistent replica.

**Saving.** :meth:`DistributedDecoTeam.save` writes each rank's agents into one shared folder. The live ranks then
agree on which ranks failed (:meth:`~sb3_deco.common.consensus.distributed.DistributedConsensus.agree`, which also
tells each that the others' files are written), and each of them writes the same ``team.json`` (atomically: the last one
replaces it with equal content), so a folder with ``team.json`` has every live agent's zip whichever rank died.
:meth:`DecoTeam.load` reads it in one process. After a ``"drop"`` the dead agents' zips are missing, and
``team.json`` lists the dead agents as fixed agents (``dropped_agents`` names them) on the live graph: load it with
``fixed_policies={agent: NullPolicy(space)}`` for each, which takes the null action they took from their death on.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import networkx as nx
import numpy as np
import torch as th
import torch.distributed as dist
from gymnasium import spaces
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.normalization import normalize_config
from sb3_deco.common.consensus.config import ConsensusConfig
from sb3_deco.common.consensus.distributed import DistributedConsensus
from sb3_deco.common.team.callbacks import TeamCallback
from sb3_deco.common.team.config import TeamConfig, resolve_options
from sb3_deco.common.team.persistence import TEAM_FILE, save_agents, write_team_file
from sb3_deco.common.team.team import DecoTeam
from sb3_deco.common.vec_env.resolution import EnvSpec

#: The consensus options a split team accepts (Metropolis weights only: both ends compute them from degrees).
DISTRIBUTED_CONSENSUS_KEYS = ("rounds", "fit_blocks", "edge_drop_prob", "allow_disconnected", "aggregation", "trim")


def null_action(space: spaces.Space, n: int) -> np.ndarray:
    """
    :param space: an agent's action space
    :param n: the number of env copies
    :return: ``(n, ...)`` the action a dead learner's agent takes: zeros (Box: clipped into its bounds; Discrete:
        the space's ``start``)
    """
    if isinstance(space, spaces.Discrete):
        return np.full(n, int(space.start), dtype=np.int64)
    if isinstance(space, spaces.MultiDiscrete):
        start = np.broadcast_to(np.asarray(getattr(space, "start", 0), dtype=np.int64), tuple(space.shape or ()))
        return np.tile(start, (n, 1))
    if isinstance(space, spaces.Box):
        return np.clip(np.zeros((n, *space.shape), dtype=space.dtype), space.low, space.high)
    return np.zeros((n, *(space.shape or ())), dtype=space.dtype)


class NullPolicy:
    """
    The fixed policy of an agent whose learner died: the null action (:func:`null_action`) whatever it observes.
    Pass one per dropped agent to :meth:`DecoTeam.load` (``fixed_policies``) to load a team saved after a drop.

    :param space: the agent's action space
    """

    def __init__(self, space: spaces.Space):
        self.space = space

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """
        :param obs: ``(n, ...)`` observations
        :return: ``(n, ...)`` null actions
        """
        return null_action(self.space, len(obs))


class DistributedDecoTeam(DecoTeam):
    """
    A :class:`~sb3_deco.common.team.team.DecoTeam` split over the ranks of a ``torch.distributed`` process group (the
    module doc has the design, its costs and its faults). Every rank builds it with the same arguments; each then
    holds the learners of its own agents in :attr:`models`, and :attr:`agents` still names the whole team.

    :param algo_class: as for :class:`~sb3_deco.common.team.team.DecoTeam` (not the Central baselines, whose agents
        share one critic object)
    :param env: as for ``DecoTeam`` (a factory, so that every rank builds the same copies)
    :param graph: the communication graph, the same on every rank
    :param n_envs: env copies, stepped on every rank
    :param seed: required (here or in ``config``): agent ``i`` is built from ``seed + i`` on whichever rank holds it
    :param consensus: a :class:`~sb3_deco.ConsensusConfig` or a dict: ``rounds``,
        ``fit_blocks``, ``edge_drop_prob``, ``allow_disconnected``, ``aggregation``, ``trim``
        (:class:`~sb3_deco.common.consensus.distributed.DistributedConsensus`; Metropolis weights only)
    :param owners: agent index -> rank (default ``i % world_size``); every rank must hold at least one agent
    :param timeout: seconds without a heartbeat before a peer's rank counts as failed (a slow rank keeps beating)
    :param on_peer_failure: ``"raise"`` or ``"drop"``
    :param group: the process group (the default one when None)
    :param verbose: 1 prints the team summary on the lowest live rank
    :param tensorboard_log: TensorBoard folder; a run writes ``<tb_log_name>/<agent>`` for each agent and
        ``<tb_log_name>/team_rank<r>`` for each rank, unnumbered (every rank must find the same folder)
    :param device: torch device of this rank's agents
    :param config: the team's other options, as for ``DecoTeam`` (``rng_streams`` is always ``"agent"``)
    :param fixed_policies: as for ``DecoTeam``, run on every rank (deterministic ones only)
    :param algo_kwargs: the algorithm's, and the old flat team keywords as for ``DecoTeam`` (deprecated)
    """

    logs_disagreement = False
    consensus: DistributedConsensus  # type: ignore[assignment]

    def __init__(
        self,
        algo_class: type[DecoOnPolicyAlgorithm],
        env: EnvSpec,
        graph: nx.Graph,
        n_envs: int | None = None,
        seed: int | None = None,
        consensus: ConsensusConfig | dict[str, Any] | None = None,
        owners: list[int] | None = None,
        timeout: float = 30.0,
        on_peer_failure: str = "raise",
        group: dist.ProcessGroup | None = None,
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
        if not dist.is_initialized():
            raise RuntimeError("torch.distributed is not initialised: call init_process_group first (or use torchrun)")
        if team.get("seed") is None:
            raise ValueError("a team split over processes needs a seed: every rank must build the same env and agents")
        if team.setdefault("rng_streams", "agent") != "agent":
            raise ValueError("a team split over processes draws from each agent's own streams: use rng_streams='agent'")
        if not (isinstance(algo_class, type) and issubclass(algo_class, DecoOnPolicyAlgorithm)):
            raise ValueError(f"algo_class must be a Deco algorithm class such as QDeco, got {algo_class!r}")
        if algo_class.shares_critic:
            raise ValueError(
                f"{algo_class.__name__}'s agents share one critic object, which cannot span processes; "
                "train it in one process with DecoTeam"
            )
        normalize = normalize_config(algo_kwargs.get("normalize"))
        if normalize is not None and normalize["reward"]:
            raise ValueError(
                "normalize with reward=True scales every agent's rewards by a team-wide statistic of all agents' "
                "rewards, which would have to cross the network; pass normalize={'reward': False} (observations only)"
            )
        # Metropolis weights are the only ones both ends of an edge compute alike (from the degrees).
        metropolis = isinstance(mixing.get("weights"), str) and mixing["weights"] == "metropolis"
        allowed = {*DISTRIBUTED_CONSENSUS_KEYS, *(["weights"] if metropolis else [])}
        unknown = sorted(k for k in mixing if k not in allowed)
        if unknown:
            raise ValueError(
                f"consensus options {unknown} are not available across processes (Metropolis weights only); "
                f"the options are {list(DISTRIBUTED_CONSENSUS_KEYS)}"
            )
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)
        self._owners, self._timeout, self._on_peer_failure = owners, timeout, on_peer_failure
        self._verbose = int(team.get("verbose", 0))
        # Every agent's own streams; stack_agents stacks this rank's own agents.
        super().__init__(
            algo_class,
            env,
            graph,
            device=device,
            config=TeamConfig(**team),
            consensus=ConsensusConfig(**mixing),
            fixed_policies=fixed_policies,
            **algo_kwargs,
        )
        self._action_tag = self.consensus.free_tag  # the tags below it are consensus's

    def _make_consensus(self, graph: nx.Graph) -> DistributedConsensus:  # type: ignore[override]
        consensus = DistributedConsensus(
            graph,
            self.agents,
            owners=self._owners,
            seed=self.seed,
            timeout=self._timeout,
            on_peer_failure=self._on_peer_failure,
            group=self.group,
            **{k: v for k, v in self.consensus_config.manager_kwargs().items() if k in DISTRIBUTED_CONSENSUS_KEYS},
        )
        self.owners = consensus.owners
        empty = sorted(set(range(self.world_size)) - set(self.owners))
        if empty:
            consensus.close()
            raise ValueError(f"rank(s) {empty} hold no agent: use at most {len(self.agents)} processes, or owners=")
        return consensus

    def _local_agents(self) -> list[str]:
        return self._agents_of(self.rank)

    # ------------------------------------------------------------------ who is where
    def _live_peers(self) -> list[int]:
        dead = self.consensus.dead_ranks
        return sorted({r for r in self.owners if r != self.rank and r not in dead})

    @property
    def writes_team_file(self) -> bool:  # type: ignore[override]
        """The lowest live rank writes ``team.json``, the team monitor and the summary lines."""
        return not self._live_peers() or self.rank < min(self._live_peers())

    def _agents_of(self, rank: int) -> list[str]:
        return [a for i, a in enumerate(self.agents) if self.owners[i] == rank]

    def _action_size(self, agent: str) -> int:
        space = self.joint_env.action_spaces[self._env_index[agent]]
        return self.n_envs * max(int(np.prod(space.shape or ())), 1)

    # ------------------------------------------------------------------ the joint action
    def _all_actions(self, own: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        peers = self._live_peers()
        payload = th.from_numpy(
            np.concatenate([np.asarray(own[a], dtype=np.float64).ravel() for a in self.models])
        ).contiguous()
        buffers = {r: th.zeros(sum(self._action_size(a) for a in self._agents_of(r)), dtype=th.float64) for r in peers}
        # Raises with "raise"; otherwise drops and logs.
        failed = self.consensus.exchange(dict.fromkeys(peers, payload), buffers, self._action_tag)
        out = dict(own)
        for r in peers:
            if r in failed:
                continue
            values, start = buffers[r].numpy(), 0
            for agent in self._agents_of(r):
                space = self.joint_env.action_spaces[self._env_index[agent]]
                size = self._action_size(agent)
                out[agent] = values[start : start + size].reshape(self.n_envs, *(space.shape or ())).astype(space.dtype)
                start += size
        for i in self.consensus.dead:
            agent = self.agents[i]
            out[agent] = null_action(self.joint_env.action_spaces[self._env_index[agent]], self.n_envs)
        return out

    # ------------------------------------------------------------------ learning
    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> DistributedDecoTeam:
        """
        :meth:`DecoTeam.learn` on every rank (call it on all of them with the same arguments). The progress bar
        and summary lines appear on the lowest live rank. Team-level callbacks (checkpoints, evaluation) need the
        whole team in one process and are refused; agent callbacks run on the rank holding the agent.
        """
        items = [] if callback is None else (list(callback) if isinstance(callback, list) else [callback])
        if any(isinstance(cb, TeamCallback) for cb in items):
            raise ValueError(
                "team callbacks (TeamCheckpointCallback, TeamEvalCallback) need the whole team in one process; "
                "in a split team, save with team.save(path) on every rank and evaluate the loaded team"
            )
        lead = self.writes_team_file
        self.verbose = self._verbose if lead else 0
        super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar and lead)
        return self

    def _run_dir(self, tb_log_name: str, reset_num_timesteps: bool) -> str:
        # SB3's numbering looks at the folders present, which other ranks are creating at the same moment.
        assert self.tensorboard_log is not None
        return os.path.join(self.tensorboard_log, tb_log_name)

    @property
    def team_log_folder(self) -> str:  # type: ignore[override]
        """Each rank logs its own view of the team."""
        return f"team_rank{self.rank}"

    # ------------------------------------------------------------------ what needs the whole team
    def _act(self, observation: dict[str, Any], deterministic: bool) -> dict[str, np.ndarray]:
        remote = sorted(a for a in observation if a in self.agents and a not in self.models)
        if remote:
            raise ValueError(
                f"{remote} live on other ranks; predict for this rank's agents {list(self.models)}, or load the "
                "saved team in one process (DecoTeam.load) to act for all of them"
            )
        return super()._act(observation, deterministic)

    def evaluate_episodes(self, *args: Any, **kwargs: Any) -> Any:
        """Refused: an episode needs every agent's policy. Save the team and evaluate ``DecoTeam.load(path, env)``."""
        raise NotImplementedError(
            "a split team cannot evaluate alone: save it (team.save(path) on every rank), then evaluate "
            "DecoTeam.load(path, env) in one process"
        )

    def estimator_r2(self, *args: Any, **kwargs: Any) -> dict[str, float]:
        """Refused for the same reason as :meth:`evaluate_episodes`."""
        raise NotImplementedError("estimator_r2 needs the whole team: evaluate DecoTeam.load(path, env)")

    # ------------------------------------------------------------------ saving
    def save(self, path: str, include_replay: bool = False) -> None:
        """
        Call on every rank with the same folder (shared by all ranks: the same machine, or a shared file system).
        Each rank writes its agents' files; the live ranks agree on the failed ones, and each writes ``team.json``
        (the module doc has what it holds after a drop).
        """
        save_agents(self.models, path, include_replay)
        self.consensus.agree()
        # Every live rank writes the same file: each writes its own under a temporary name, then renames it.
        with tempfile.TemporaryDirectory(prefix=f".team-rank{self.rank}-", dir=path) as tmp:
            write_team_file(tmp, self._team_file_data())
            os.replace(os.path.join(tmp, TEAM_FILE), os.path.join(path, TEAM_FILE))

    def _team_file_data(self) -> dict[str, Any]:
        meta = super()._team_file_data()
        meta["verbose"] = self._verbose  # the team's, not this rank's (learn() silences all but the lead)
        dead = [self.agents[i] for i in sorted(self.consensus.dead)]
        if dead:
            live = [a for a in meta["agents"] if a not in dead]
            edges = [e for e in meta["graph_edges"] if not set(e) & set(dead)]
            graph = nx.Graph(edges)
            graph.add_nodes_from(live)
            meta.update(agents=live, graph_edges=edges, dropped_agents=dead)
            meta["fixed_agents"] = sorted({*meta["fixed_agents"], *dead})
            if not nx.is_connected(graph):  # each component went on alone
                meta["consensus"]["allow_disconnected"] = True
        return meta

    def close(self) -> None:
        """Close the env copies and stop the heartbeats (on every rank, before ``destroy_process_group``)."""
        super().close()
        self.consensus.close()
