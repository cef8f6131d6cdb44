"""Building a team's parts: the joint env, the team's agents, and one learner per agent.

:class:`~sb3_deco.common.team.team.DecoTeam`'s constructor, its ``load`` and the team split over processes all build
through these functions, so that a team is assembled one way whichever of them makes it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import networkx as nx
import numpy as np
import torch as th
from pettingzoo import ParallelEnv

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.estimation.columns import term_members
from sb3_deco.common.estimation.config import FLAT_KEYWORDS, resolve_estimator_config
from sb3_deco.common.team.config import TeamConfig
from sb3_deco.common.team.memory import GIB, check_team_memory, release_memory
from sb3_deco.common.vec_env.agent_view import AgentVecEnv
from sb3_deco.common.vec_env.batched import BatchedJointEnv, is_batched_env
from sb3_deco.common.vec_env.joint import JointVecEnv
from sb3_deco.common.vec_env.resolution import EnvSpec, env_factory
from sb3_deco.common.vec_env.subproc import SubprocJointVecEnv

JointEnv = JointVecEnv | BatchedJointEnv | SubprocJointVecEnv
SelfClosable = TypeVar("SelfClosable", bound="ClosableTeam")
#: Learners planned to hold this much first collect unreachable teams and hand freed memory back
#: (:func:`~sb3_deco.common.team.memory.release_memory`, a tenth of a second: not worth it for small teams).
RELEASE_BEFORE_GIB = 0.25


@dataclass
class JointEnvParts:
    """The joint env a team steps, and how to make a fresh env for evaluation."""

    joint_env: JointEnv
    #: Env copies stepped together.
    n_envs: int
    #: A zero-argument factory of one ParallelEnv (None for an instance that cannot be copied).
    factory: Callable[[], ParallelEnv] | None
    #: The env instance the team was given, if any.
    instance: ParallelEnv | None


def build_joint_env(env: EnvSpec, n_envs: int, env_workers: int) -> JointEnvParts:
    """
    :param env: a factory, a ParallelEnv instance, or a batched env (:class:`~sb3_deco.DecoTeam`'s ``env``)
    :param n_envs: env copies (a batched env's ``num_envs`` wins; 1 or that number are accepted)
    :param env_workers: worker processes stepping ParallelEnv copies (0: in this process)
    :return: the joint env and its factory
    """
    if is_batched_env(env):
        # All copies in one object (e.g. sb3_deco_envs.spread_vec.VectorSpread); it evaluates on its ParallelEnv twin.
        if n_envs not in (1, env.num_envs):  # type: ignore[union-attr]
            raise ValueError(f"n_envs={n_envs} differs from the batched env's num_envs={env.num_envs}")  # type: ignore[union-attr]
        return JointEnvParts(BatchedJointEnv(env), int(env.num_envs), getattr(env, "make_parallel_env", None), None)  # type: ignore[union-attr]
    factory, instance = env_factory(env, n_envs)
    if instance is not None and n_envs == 1:
        fns: list[Callable[[], ParallelEnv]] = [lambda: instance]
    else:
        assert factory is not None
        fns = [factory] * n_envs
    joint: JointEnv
    if env_workers:
        if factory is None:
            raise ValueError("env_workers needs an env factory, or an EzPickle env that rebuilds")
        joint = SubprocJointVecEnv(fns, env_workers)
    else:
        joint = JointVecEnv(fns)
    return JointEnvParts(joint, n_envs, factory, instance)


def team_agents(
    env_agents: list[str], fixed_policies: dict[str, Any], expected_agents: list[str] | None
) -> tuple[list[str], dict[str, int]]:
    """
    :param env_agents: every agent of the env, in ``possible_agents`` order
    :param fixed_policies: the agents outside the team, with their policies
    :param expected_agents: the agents a saved team had (None: not a load)
    :return: the team's learners and every env agent's index
    """
    unknown = sorted(set(fixed_policies) - set(env_agents))
    if unknown:
        raise ValueError(f"fixed_policies names {unknown}, which are not agents of the env {env_agents}")
    agents = [a for a in env_agents if a not in fixed_policies]
    if not agents:
        raise ValueError("fixed_policies covers every agent of the env: the team needs at least one learner")
    if expected_agents is not None and agents != list(expected_agents):
        raise ValueError(f"the env's agents {agents} do not match the saved team's agents {expected_agents}")
    return agents, {a: i for i, a in enumerate(env_agents)}


def check_action_spaces(algo_class: type[DecoOnPolicyAlgorithm], joint_env: JointEnv, agents: dict[str, int]) -> None:
    """:raises ValueError: for a learner whose action space ``algo_class`` does not support"""
    for agent, index in agents.items():
        space = joint_env.action_spaces[index]
        if not algo_class.supports_action_space(space):
            raise ValueError(f"{algo_class.__name__} does not support {agent}'s action space {space}")


def check_memory(
    joint_env: JointEnv, models: list[DecoOnPolicyAlgorithm], samples: int, memory_limit: float | None
) -> int:
    """
    :return: the bytes ``models`` (built or not) will hold with ``samples`` more replay samples each
    :raises MemoryError: if that is more than ``memory_limit`` GiB
        (:func:`~sb3_deco.common.team.memory.check_team_memory`)
    """
    state_of = joint_env.env_name if joint_env.uses_env_state else None
    return check_team_memory(models, samples, memory_limit, state_of)


def build_models(
    algo_class: type[DecoOnPolicyAlgorithm],
    joint_env: JointEnv,
    team: list[str],
    env_index: dict[str, int],
    graph: nx.Graph,
    local: list[str],
    config: TeamConfig,
    device: th.device | str,
    algo_kwargs: dict[str, Any],
) -> dict[str, DecoOnPolicyAlgorithm]:
    """
    Build the learners of ``local`` (a subset of the team, in team order).

    Agent ``i`` (its index in ``team``) is built with ``seed + i``, so that a subset of the agents, built alone in
    another process, starts from the same networks and streams. The memory they will hold is estimated on their
    settings first, before any network or buffer is allocated.

    :param algo_class: the algorithm
    :param joint_env: the team's joint env
    :param team: the team's learners
    :param env_index: every env agent's index
    :param graph: the graph on team indices
    :param local: the learners to build here
    :param config: the team's options (``seed``, ``estimator_kappa``, ``rng_streams``, ``memory_limit``)
    :param device: torch device
    :param algo_kwargs: the algorithm's keywords (``policy`` and ``estimator`` included, or its former flat keywords)
    :return: agent -> learner
    """
    seed, estimator_kappa = config.seed, config.estimator_kappa
    algo_kwargs = dict(algo_kwargs)
    policy = algo_kwargs.pop("policy", "MlpPolicy")
    flat = {k: algo_kwargs.pop(k) for k in list(algo_kwargs) if k in FLAT_KEYWORDS or k == "estimator_kwargs"}
    estimator = resolve_estimator_config(algo_kwargs.pop("estimator", None), flat, "DecoTeam")
    if estimator.seed is None:
        estimator = dataclasses.replace(estimator, seed=int(np.random.default_rng(seed).integers(2**31 - 1)))
    per_agent = {}
    for agent in local:
        i = team.index(agent)
        kwargs: dict[str, Any] = dict(algo_kwargs, estimator=estimator)
        kappa = 1 if estimator_kappa is None and estimator.form == "terms" else estimator_kappa
        if kappa is not None:
            hops = nx.single_source_shortest_path_length(graph, i, cutoff=int(kappa))
            neighbours = sorted(env_index[team[j]] for j in hops if j != i)
            kwargs["estimator"] = dataclasses.replace(estimator, neighbours=neighbours)
        per_agent[agent] = kwargs
    plans = [
        algo_class(
            policy,
            AgentVecEnv(joint_env, env_index[agent]),
            device=device,
            _init_setup_model=False,
            **{**kwargs, "verbose": 0},
        )
        for agent, kwargs in per_agent.items()
    ]
    if check_memory(joint_env, plans, 0, config.memory_limit) >= RELEASE_BEFORE_GIB * GIB:
        release_memory()  # a team trained before, and dropped, leaves no garbage nor heap behind for this one
    models = {}
    for agent, kwargs in per_agent.items():
        i = team.index(agent)
        model = algo_class(
            policy,
            AgentVecEnv(joint_env, env_index[agent]),
            seed=None if seed is None else seed + i,
            device=device,
            **kwargs,
        )
        if config.rng_streams == "agent":
            model.own_random_streams()
        models[agent] = model
    check_joint_compatible(joint_env, team, local, models)
    return models


class ClosableTeam:
    """A team's ``with`` block: ``with DecoTeam(...) as team:`` closes it at the block's end (its ``close()``)."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: SelfClosable) -> SelfClosable:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def close_team(team: Any) -> None:
    """
    :meth:`DecoTeam.close <sb3_deco.common.team.team.DecoTeam.close>`: close the env copies (stopping their worker
    processes) and the monitor file, empty the learners' rollout buffers, and hand the freed memory back
    (:func:`~sb3_deco.common.team.memory.release_memory`). The policies stay: a closed team predicts and saves.

    :param team: the team
    """
    team.joint_env.close()
    team.monitor.close()
    for model in team.models.values():
        model.rollout_buffer.release()
    release_memory()


def check_joint_compatible(
    joint_env: JointEnv, team: list[str], local: list[str], models: dict[str, DecoOnPolicyAlgorithm]
) -> None:
    """
    :raises ValueError: for a joint compatible critic where the team cannot form every agent's standardised
        action at the rollout's end: beside fixed policies (which have none), or in a team split over processes
    """
    if not any(model.joint_compatible_critic for model in models.values()):
        return
    if len(team) < len(joint_env.agents):
        raise ValueError(
            "a joint compatible critic reads every env agent's standardised action, and fixed policies have none: "
            "let every agent learn, or use critic_architecture='mlp'"
        )
    if list(local) != list(team):
        raise ValueError(
            "a joint compatible critic reads every agent's standardised actions, which a team split over "
            "processes does not exchange: train it in one DecoTeam, or use critic_architecture='mlp'"
        )


def tie_critics(algo_class: type[DecoOnPolicyAlgorithm], models: dict[str, DecoOnPolicyAlgorithm]) -> None:
    """The Central baselines use one critic: the first agent's, which only it trains."""
    if not algo_class.shares_critic:
        return
    owner, *others = models.values()
    for model in others:
        model.policy.critic = owner.policy.critic
        model.trains_critic = False


def link_reward_terms(models: dict[str, DecoOnPolicyAlgorithm]) -> None:
    """
    Hand each ``form="terms"`` estimator its neighbours' estimators, whose terms its estimate of ``r̄`` adds: the
    in-process form of the neighbours sending their terms' parameters after each local fit (a term's parameters are
    read where they are, as fitted, instead of copied).

    :param models: the learners this process holds
    :raises ValueError: where a neighbour's learner is not among them (another process's, or a fixed agent)
    """
    by_index = {model.agent_index: model for model in models.values()}
    for agent, model in models.items():
        estimator = model.estimator
        if estimator is None or estimator.config.form != "terms":
            continue
        sizes = [1] * len(estimator.action_spaces)
        peers = [j for j in term_members(estimator.config, sizes, model.agent_index) if j != model.agent_index]
        missing = [j for j in peers if j not in by_index]
        if missing:
            raise ValueError(
                f"{agent}'s reward estimator (form='terms') adds the terms of agents {missing}, which have no learner "
                "in this process: the 'terms' estimator needs its whole neighbourhood in one DecoTeam (a split team "
                "exchanges parameter vectors only), and no fixed-policy agent inside the neighbourhood"
            )
        estimator.peers = [e for e in (by_index[j].estimator for j in peers) if e is not None]
