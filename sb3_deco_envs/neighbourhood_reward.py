"""Spatially discounted neighbourhood rewards: each agent trains on ``r^i + alpha * sum_{j in N(i)} r^j``.

Chu, Chinchali & Katti, "Multi-agent reinforcement learning for networked system control" (ICLR 2020), Sec. 3.1,
stabilise independent learners with a *spatial discount factor* ``alpha``: agent ``i`` is given
``sum_j alpha^{d(i, j)} r^j`` over the agents ``j`` at graph distance ``d(i, j)`` (their code,
``cts198859/deeprl_network``, sums over every distance; ``alpha = 0`` is the private reward, ``alpha = 1`` the
sum of all rewards). ``max_distance`` truncates the sum: 1 (the default) gives ``r^i + alpha * sum_{j in N(i)}
r^j``, ``None`` Chu et al.'s whole network.

The wrappers change the rewards the learners see and nothing else. Every agent's info gets ``"private_reward"``
(its own ``r^i``) and, unless the env reports its own, ``"team_reward"`` (``mean_i r^i``): the library scores
episodes by that *score*, so the team objective stays visible while the returns are those of the mixed rewards.

- :class:`NeighbourhoodReward` wraps a PettingZoo ``ParallelEnv``;
- :class:`BatchedNeighbourhoodReward` wraps a batched env (``is_batched = True``, e.g.
  :class:`sb3_deco_envs.cacc_vec.VectorCACC`);
- :func:`neighbourhood_reward` picks the right one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import networkx as nx
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper


def neighbourhood_weights(
    graph: nx.Graph, agents: Sequence[str], alpha: float, max_distance: int | None = 1
) -> np.ndarray:
    """
    :param graph: the communication graph; nodes are the agents' names or ``0..N-1`` in ``agents`` order
    :param agents: the agents, in order
    :param alpha: the spatial discount factor, in ``[0, 1]``
    :param max_distance: the largest graph distance that contributes (``None``: all)
    :return: ``(N, N)`` weights ``W[i, j] = alpha^d(i, j)`` for ``d(i, j) <= max_distance``, else 0 (``W[i, i] = 1``)
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha is a discount factor in [0, 1], got {alpha}")
    if max_distance is not None and int(max_distance) < 0:
        raise ValueError(f"max_distance must be >= 0 or None, got {max_distance}")
    nodes = list(agents) if set(graph.nodes) == set(agents) else list(range(len(agents)))
    if set(graph.nodes) != set(nodes):
        raise ValueError(f"graph nodes must be the agents' names or 0..{len(agents) - 1}, got {sorted(graph.nodes)}")
    distance = dict(nx.all_pairs_shortest_path_length(graph, cutoff=max_distance))
    weights = np.zeros((len(nodes), len(nodes)))
    for i, a in enumerate(nodes):
        for j, b in enumerate(nodes):
            if b in distance[a]:
                weights[i, j] = alpha ** distance[a][b]
    return weights


def _mix(weights: np.ndarray, rewards: np.ndarray) -> np.ndarray:
    # Row i: sum_j W[i, j] r^j (W[i, i] = 1), a plain weighted sum: no matrix product, so no BLAS-dependent rounding.
    return (weights[..., :, :] * rewards[..., None, :]).sum(axis=-1)


class NeighbourhoodReward(BaseParallelWrapper):
    """
    A ``ParallelEnv`` whose agents receive spatially discounted neighbourhood rewards (module doc).

    :param env: the env to wrap
    :param graph: the communication graph
    :param alpha: the spatial discount factor
    :param max_distance: the largest graph distance that contributes (1: the neighbours; ``None``: all)
    """

    def __init__(self, env: Any, graph: nx.Graph, alpha: float, max_distance: int | None = 1) -> None:
        super().__init__(env)
        self.alpha, self.max_distance = float(alpha), max_distance
        self.weights = neighbourhood_weights(graph, list(env.possible_agents), self.alpha, max_distance)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """:return: the env's step, with the mixed rewards and the private ones in the infos"""
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        agents = [a for a in self.env.possible_agents if a in rewards]
        private = np.array([rewards[a] for a in agents], dtype=np.float64)
        index = [self.env.possible_agents.index(a) for a in agents]
        mixed = _mix(self.weights[np.ix_(index, index)], private)
        team = float(private.mean()) if agents else 0.0
        infos = {a: dict(infos.get(a, {})) for a in agents}
        for k, a in enumerate(agents):
            infos[a]["private_reward"] = float(private[k])
            infos[a].setdefault("team_reward", team)
        return obs, {a: float(mixed[k]) for k, a in enumerate(agents)}, terms, truncs, infos


class BatchedNeighbourhoodReward:
    """
    The same for a batched env (``is_batched = True``); other attributes are the wrapped env's.

    :param env: the batched env to wrap
    :param graph: the communication graph
    :param alpha: the spatial discount factor
    :param max_distance: the largest graph distance that contributes
    """

    is_batched = True

    def __init__(self, env: Any, graph: nx.Graph, alpha: float, max_distance: int | None = 1) -> None:
        self.env, self.graph, self.alpha, self.max_distance = env, graph, float(alpha), max_distance
        self.weights = neighbourhood_weights(graph, list(env.possible_agents), self.alpha, max_distance)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_") or name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """:return: the wrapped env's reset"""
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """:return: the env's step, with the mixed rewards; ``infos["private_reward"]`` is agent -> array"""
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        agents = list(self.env.possible_agents)
        private = np.stack([np.asarray(rewards[a], dtype=np.float64) for a in agents], axis=-1)  # (num_envs, N)
        mixed = _mix(self.weights, private)
        infos = dict(infos)
        infos["private_reward"] = {a: private[:, i] for i, a in enumerate(agents)}
        infos.setdefault("team_reward", private.mean(axis=-1))
        return obs, {a: mixed[:, i] for i, a in enumerate(agents)}, terms, truncs, infos

    def make_parallel_env(self, **overrides: Any) -> NeighbourhoodReward:
        """:return: the wrapped env's ``ParallelEnv`` twin, wrapped alike"""
        return NeighbourhoodReward(self.env.make_parallel_env(**overrides), self.graph, self.alpha, self.max_distance)

    def close(self) -> None:
        """Close the wrapped env."""
        self.env.close()


def neighbourhood_reward(env: Any, graph: nx.Graph, alpha: float, max_distance: int | None = 1) -> Any:
    """:return: ``env`` in :class:`BatchedNeighbourhoodReward` if it is batched, else in :class:`NeighbourhoodReward`"""
    cls = BatchedNeighbourhoodReward if getattr(env, "is_batched", False) else NeighbourhoodReward
    return cls(env, graph, alpha, max_distance)
