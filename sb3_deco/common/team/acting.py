"""The team at execution: every learner acts on its own observation, the fixed agents on theirs.

Decentralised execution needs nothing but each agent's own observation; this module holds how observations are
encoded as the networks read them, how a team of learners and fixed policies acts, and the fresh-env measure of
how well the agents' reward estimators know the team reward.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_deco.common.vec_env.joint import STRUCTURED_SPACES, JointVecEnv, encode_observation, is_channel_last_image


def encode(space: spaces.Space, obs: Any) -> Any:
    """
    :param space: the agent's observation space as the env gives it
    :param obs: one observation or a batch
    :return: the observation as the model reads it: Dict / Tuple flattened (a list is a batch of them),
        channel-last images transposed
    """
    if is_channel_last_image(space):
        return encode_observation(space, obs)
    if not isinstance(space, STRUCTURED_SPACES):
        return obs
    if isinstance(obs, list):
        return np.stack([encode_observation(space, o) for o in obs])
    return encode_observation(space, obs)


def check_observation(team: Any, observation: Any, partial: bool) -> None:
    """
    :param team: the team (its env agents, learners held here and fixed policies)
    :param observation: what :meth:`~sb3_deco.common.team.team.DecoTeam.predict` was given
    :param partial: accept a dict without some agents (PettingZoo envs drop the agents that have left)
    :raises ValueError: for anything but a dict, keys that are not the env's agents, a missing agent (unless
        ``partial``), or an observation of the wrong shape, naming the agent and the shape expected
    """
    if not isinstance(observation, Mapping):
        raise ValueError(
            f"observation must be a dict agent -> observation (as the env's reset and step return), got "
            f"{type(observation).__name__}; e.g. team.predict(dict(zip({team.env_agents[:2]}, ...)))"
        )
    unknown = sorted(set(observation) - set(team.env_agents), key=str)
    if unknown:
        raise ValueError(f"observation has keys {unknown} that are not agents of this env {team.env_agents}")
    # The agents this process acts for: all of them, or a split team's own (and the fixed policies).
    acting = [a for a in team.env_agents if a in team.models or a in team.fixed_policies]
    missing = [a for a in acting if a not in observation]
    if missing and not partial:
        raise ValueError(
            f"observation lacks the agent(s) {missing}: pass every agent's observation, or predict(..., "
            "partial=True) to act only for the agents present (e.g. where agents have left the episode)"
        )
    for agent, obs in observation.items():
        space = team.joint_env.raw_observation_spaces[team._env_index[agent]]
        if isinstance(space, STRUCTURED_SPACES) or space.shape is None:
            continue  # Dict / Tuple observations: their encoding checks them
        shape, expected = np.shape(obs), tuple(space.shape)
        if shape != expected and shape[1:] != expected:
            raise ValueError(
                f"{agent}'s observation has shape {shape}; its observation space {space} expects {expected} "
                f"(one observation) or (n, *{expected}) (a batch)"
            )


def fixed_action(policy: Any, obs: np.ndarray) -> np.ndarray:
    """
    :return: the actions of a fixed policy (a function of a batch of observations, or anything with SB3's
        ``predict``, which acts deterministically) on the batch ``obs``
    """
    if hasattr(policy, "predict"):
        return np.asarray(policy.predict(obs, deterministic=True)[0])
    return np.asarray(policy(obs))


def act(team: Any, observation: dict[str, Any], deterministic: bool) -> dict[str, np.ndarray]:
    """
    :param team: the team (its learners, fixed policies and joint env)
    :param observation: agent -> encoded observation, one or a batch
    :param deterministic: take each policy's mode
    :return: agent -> action, the same kind of array whoever acts
    """
    actions = {}
    for agent, obs in observation.items():
        if agent in team.models:
            with team.models[agent].random_streams():
                actions[agent] = team.models[agent].predict(obs, deterministic=deterministic)[0]
            continue
        index = team._env_index[agent]
        space = team.joint_env.observation_spaces[index]
        single = np.asarray(obs).shape == space.shape
        batch = np.asarray(obs)[None] if single else np.asarray(obs)
        # The same kind of array as a learner's predict gives: the action space's dtype, and for one
        # observation the action's own shape (a 0-d array for Discrete, as SB3's predict returns).
        action = np.asarray(
            fixed_action(team.fixed_policies[agent], batch), dtype=team.joint_env.action_spaces[index].dtype
        )
        actions[agent] = action[0, ...] if single else action
    return actions


def eval_env(factory: Callable[[], ParallelEnv] | None, instance: ParallelEnv | None) -> ParallelEnv:
    """:return: a fresh env from ``factory``, else the ``instance`` itself"""
    if factory is not None:
        return factory()
    if instance is None:
        raise ValueError(
            "this team trains on a batched env without make_parallel_env(): evaluate it with "
            "sb3_deco.common.team.evaluation.run_episodes on an equivalent PettingZoo ParallelEnv"
        )
    return instance


def fresh_joint_env(
    team: Any, seed: int | None, factory: Callable[[], ParallelEnv] | None = None
) -> tuple[JointVecEnv, dict[str, np.ndarray], np.ndarray]:
    """
    :param team: the team whose team reward the env's steps give (its team agents)
    :param seed: reset seed
    :param factory: the env to make (else the team's own factory, or the instance it trains on)
    :return: one in-process copy of the env as a joint env, reset, with its observations and global states
    """
    joint = JointVecEnv([factory or team._factory or (lambda: team._instance)])
    joint.team_indices = team.joint_env.team_indices
    joint.seed(seed)
    obs, states = joint.reset()
    return joint, obs, states


def fresh_estimator_r2(team: Any, n_steps: int, seed: int | None, deterministic: bool) -> dict[str, float]:
    """
    :return: agent -> ``R²`` of its reward estimator against ``r̄`` on ``n_steps`` fresh joint steps
        (:meth:`~sb3_deco.common.team.team.DecoTeam.estimator_r2`)
    """
    joint, obs, states = fresh_joint_env(team, seed)
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for _ in range(n_steps):
        actions = team._act(obs, deterministic)  # the joint env's observations are encoded already
        step = joint.step([joint.executed_action(i, actions[a]) for i, a in enumerate(team.env_agents)])
        rows.append((states, step.joint_actions, step.team_rewards))
        obs, states = step.obs, step.states
    all_states, all_joint, target = (np.concatenate(parts) for parts in zip(*rows, strict=True))
    variance = float(np.var(target))
    return {
        agent: 1.0 - float(np.mean((model.predict_team_reward(all_states, all_joint) - target) ** 2)) / variance
        for agent, model in team.models.items()
    }
