"""Team-return evaluation on a PettingZoo ``ParallelEnv``, shared by :class:`DecoTeam` and the examples."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

ActFn = Callable[[dict[str, Any]], dict[str, Any]]


def step_team_reward(infos: dict[str, dict[str, Any]], rewards: dict[str, float], agents: list[str]) -> float:
    """
    The team reward of one step: the env's standard ``info["team_reward"]`` where it reports one (so that a
    reshaped objective, e.g. Spread's ``"nearest"``, is still scored on the standard one), else the mean of
    the agents' rewards.
    """
    first = infos.get(agents[0], {}) if infos else {}
    if "team_reward" in first:
        return float(first["team_reward"])
    return float(np.mean([rewards[a] for a in agents]))


def evaluate_team(
    env: ParallelEnv,
    act: ActFn,
    n_episodes: int = 100,
    seed: int | None = None,
    max_steps: int = 100_000,
) -> np.ndarray:
    """
    Run whole episodes and return their team returns (sum over steps of the team reward).

    :param env: the env to run (it is reset at every episode)
    :param act: observation dict -> action dict
    :param n_episodes: number of episodes
    :param seed: episode ``k`` is reset with ``seed + k``, so that two policies can be compared paired
    :param max_steps: safety cap on the length of an episode of a continuing env
    :return: ``(n_episodes,)`` team returns
    """
    agents = list(env.possible_agents)
    returns = np.zeros(n_episodes)
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=None if seed is None else seed + episode)
        total = 0.0
        for _ in range(max_steps):
            obs, rewards, terminations, truncations, infos = env.step(act(obs))
            total += step_team_reward(infos, rewards, agents)
            if not env.agents or all(terminations[a] or truncations[a] for a in agents):
                break
        returns[episode] = total
    return returns


def random_policy(env: ParallelEnv, seed: int | None = None) -> ActFn:
    """
    :param env: the env whose action spaces to sample
    :param seed: seed of the action spaces' samplers
    :return: the uniform random policy, as an ``act`` function for :func:`evaluate_team`
    """
    agents = list(env.possible_agents)
    action_spaces = {a: copy.deepcopy(env.action_space(a)) for a in agents}
    for i, a in enumerate(agents):
        action_spaces[a].seed(None if seed is None else seed + i)
    return lambda obs: {a: action_spaces[a].sample() for a in obs}
