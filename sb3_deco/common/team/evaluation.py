"""Team-return evaluation on a PettingZoo ``ParallelEnv``, shared by :class:`DecoTeam` and the examples.

The team return is ``Σ_t r̄_t`` with ``r̄ = mean_i r^i``, the objective of the paper (and what the Central
baselines train on). An env may score itself differently (Spread's ``info["team_reward"]`` is mpe2's coverage
objective in every reward mode): that is reported beside it as the *score*.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from sb3_deco.common.param_checks import check_n_episodes

ActFn = Callable[[dict[str, Any]], dict[str, Any]]


def step_score(infos: dict[str, dict[str, Any]], team_reward: float, agents: list[str]) -> float:
    """
    The env's own score of one step: its ``info["team_reward"]`` where it reports one (e.g. Spread's mpe2
    coverage objective, whatever ``reward_mode`` the agents train on), else the team reward ``r̄``.
    """
    first = infos.get(agents[0], {}) if infos else {}
    return float(first["team_reward"]) if "team_reward" in first else team_reward


@dataclass
class EpisodeStats:
    """Per-episode results of :func:`run_episodes`; every array is ``(n_episodes,)``."""

    #: ``Σ_t r̄_t`` with ``r̄ = mean_i r^i``: the objective every algorithm here maximises
    returns: np.ndarray
    #: ``Σ_t`` of the env's own score (:func:`step_score`); equal to ``returns`` where the env reports none
    scores: np.ndarray
    lengths: np.ndarray
    #: info key -> per-episode sum over steps of that numeric info value (e.g. Spread's ``"collisions"``)
    info_sums: dict[str, np.ndarray] = field(default_factory=dict)
    #: info key -> its value at the episode's last step (e.g. Spread's ``"occupied_landmarks"``)
    info_final: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> dict[str, float]:
        """:return: mean and standard deviation of every per-episode quantity, flat (``return_mean``, ...)"""
        out: dict[str, float] = {}
        columns = {"return": self.returns, "score": self.scores, "length": self.lengths}
        columns.update({f"{k}_sum": v for k, v in self.info_sums.items()})
        columns.update({f"{k}_final": v for k, v in self.info_final.items()})
        for name, values in columns.items():
            out[f"{name}_mean"], out[f"{name}_std"] = float(np.mean(values)), float(np.std(values))
        return out


def env_info_keys(env: ParallelEnv) -> tuple[str, ...]:
    """:return: the numeric per-step infos ``env`` declares worth recording (its ``info_keys``; none if it has none)"""
    return tuple(getattr(getattr(env, "unwrapped", env), "info_keys", ()))


def run_episodes(
    env: ParallelEnv,
    act: ActFn,
    n_episodes: int = 100,
    seed: int | None = None,
    max_steps: int = 100_000,
    info_keys: Sequence[str] | None = None,
    team_agents: Sequence[str] | None = None,
) -> EpisodeStats:
    """
    Run whole episodes and record, per episode, the team return, the env's score and numeric infos.

    :param env: the env to run (it is reset at every episode)
    :param act: observation dict -> action dict
    :param n_episodes: number of episodes
    :param seed: episode ``k`` is reset with ``seed + k``, so that two policies can be compared paired
    :param max_steps: safety cap on the length of an episode of a continuing env
    :param info_keys: numeric per-step info values to sum and to read at the last step, where present (None: the
        env's own ``info_keys``, :func:`env_info_keys`)
    :param team_agents: the agents whose mean reward is ``r̄`` (all of them by default)
    :return: the per-episode statistics
    :raises ValueError: for ``n_episodes < 1`` (the mean of no episodes is not a result)
    """
    n_episodes = check_n_episodes(n_episodes)
    agents = list(env.possible_agents)
    info_keys = env_info_keys(env) if info_keys is None else tuple(info_keys)
    team = list(team_agents) if team_agents is not None else agents
    returns, scores, lengths = np.zeros(n_episodes), np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    sums: dict[str, np.ndarray] = {}
    finals: dict[str, np.ndarray] = {}
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=None if seed is None else seed + episode)
        for _ in range(max_steps):
            obs, rewards, terminations, truncations, infos = env.step(act(obs))
            r_bar = float(np.mean([rewards[a] for a in team]))
            returns[episode] += r_bar
            scores[episode] += step_score(infos, r_bar, agents)
            lengths[episode] += 1
            first = infos.get(agents[0], {}) if infos else {}
            for key in info_keys:
                if key in first:
                    sums.setdefault(key, np.zeros(n_episodes))[episode] += float(first[key])
                    finals.setdefault(key, np.zeros(n_episodes))[episode] = float(first[key])
            if not env.agents or all(terminations[a] or truncations[a] for a in agents):
                break
    return EpisodeStats(returns, scores, lengths, sums, finals)


def evaluate_team(
    env: ParallelEnv,
    act: ActFn,
    n_episodes: int = 100,
    seed: int | None = None,
    max_steps: int = 100_000,
) -> np.ndarray:
    """
    :return: the team returns ``Σ_t r̄_t`` of whole episodes (:func:`run_episodes`, same parameters)
    """
    return run_episodes(env, act, n_episodes, seed, max_steps).returns


def stand_still_policy(env: ParallelEnv) -> ActFn:
    """
    :param env: an env with Box actions whose all-zero action means "no force" (Spread's continuous actions)
    :return: the policy that always executes the all-zero action (clipped into the box)
    """
    agents = list(env.possible_agents)
    zeros = {
        a: np.clip(np.zeros(env.action_space(a).shape, np.float32), env.action_space(a).low, env.action_space(a).high)
        for a in agents
    }  # type: ignore[attr-defined]
    return lambda obs: {a: zeros[a].copy() for a in obs}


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
