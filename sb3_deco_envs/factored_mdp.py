"""A factored networked MDP for many agents: nothing in it enumerates joint actions.

The tabular :class:`sb3_deco_envs.random_mdp.RandomNetworkedMDP` stores ``P(s'|s, a)`` and ``R^i(s, a)`` over all
``A^N`` joint actions, which cannot exist at ``N = 100``. Here the joint action enters through per-agent effects only:

- transitions: ``P(s'|s, a) ∝ exp(Σ_i W_i[s, a^i, s'] / √N)``, so no single agent steers the state at large ``N``
  and the logits keep their scale as ``N`` grows;
- rewards: agent ``i``'s mean reward depends on its own action and its graph neighbours' actions,
  ``R^i(s, a) = B_i[s, a^i] + mean_{j ∈ N(i)} C_i[s, a^i, a^j]`` (``B ~ U[0, 2]``, ``C ~ U[0, 2]``), and the
  reward received adds ``U[-0.5, 0.5]`` noise. The team objective is the average of ``r̄ = mean_i r^i``.

A step costs ``O(N · S + |E| )``; the tables hold ``N · S² · A + N · S · A + 2|E| · S · A²`` numbers. Observations
and the global state are the state index ``Discrete(S)``, as in the tabular env, so every agent's observation and
state features stay the same size whatever ``N``. The communication graph is part of the instance (the rewards
follow its edges): pass it, or take the ring (the default) or :func:`sb3_deco_envs.random_mdp.random_connected_graph`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium
import networkx as nx
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from sb3_deco_envs.random_mdp import step_output


class FactoredNetworkedMDP(ParallelEnv, EzPickle):
    """
    :param n_agents: number of agents N
    :param n_states: number of global states S
    :param n_actions: actions A of each agent
    :param edges: the graph's edges ``(i, j)`` on ``0..N-1`` (a ring when None); rewards couple neighbours
    :param seed: seed of the instance (``W``, ``B``, ``C``)
    :param max_steps: truncate every agent after this many steps (None: the task goes on forever)
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "factored_networked_mdp_v0", "is_parallelizable": True}

    def __init__(
        self,
        n_agents: int = 10,
        n_states: int = 10,
        n_actions: int = 2,
        edges: list[tuple[int, int]] | None = None,
        seed: int = 0,
        max_steps: int | None = None,
    ) -> None:
        if edges is None:
            edges = [(i, (i + 1) % n_agents) for i in range(n_agents)] if n_agents > 1 else []
        edges = [(int(u), int(v)) for u, v in edges]
        EzPickle.__init__(self, n_agents, n_states, n_actions, edges, seed, max_steps)
        for name, value in (("n_agents", n_agents), ("n_states", n_states), ("n_actions", n_actions)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps must be None or a positive integer, got {max_steps!r}")
        if any(not (0 <= u < n_agents and 0 <= v < n_agents) or u == v for u, v in edges):
            raise ValueError(f"edges must join two different agents among 0..{n_agents - 1}")
        self.n_agents, self.n_states, self.n_actions = int(n_agents), int(n_states), int(n_actions)
        self.max_steps = max_steps
        self.graph = nx.Graph()
        self.graph.add_nodes_from(range(self.n_agents))
        self.graph.add_edges_from(edges)
        rng = np.random.default_rng(seed)
        n, s, a = self.n_agents, self.n_states, self.n_actions
        self.transition_logits = rng.normal(size=(n, s, a, s))
        self.own_reward = rng.uniform(0.0, 2.0, size=(n, s, a))
        # Directed pairs (i, j) for every edge, both ways: agent i's reward term on neighbour j's action.
        pairs = [(u, v) for u, v in self.graph.edges()] + [(v, u) for u, v in self.graph.edges()]
        self._pair_i = np.array([p[0] for p in pairs], dtype=np.int64)
        self._pair_j = np.array([p[1] for p in pairs], dtype=np.int64)
        self.pair_reward = rng.uniform(0.0, 2.0, size=(len(pairs), s, a, a))
        degree = np.bincount(self._pair_i, minlength=n).astype(np.float64)
        self._pair_weight = 1.0 / np.maximum(degree[self._pair_i], 1.0)
        self._agent_index = np.arange(n)
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self.observation_spaces = {ag: gymnasium.spaces.Discrete(s) for ag in self.possible_agents}
        self.action_spaces = {ag: gymnasium.spaces.Discrete(a) for ag in self.possible_agents}
        self.state_space = gymnasium.spaces.Discrete(s)
        self._np_random: np.random.Generator | None = None
        self.render_mode = None
        self._state = 0
        self._t = 0

    def observation_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """:return: ``Discrete(S)``, the state index"""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """:return: ``Discrete(A)``"""
        return self.action_spaces[agent]

    def mean_rewards(self, state: int, joint: np.ndarray) -> np.ndarray:
        """
        :param state: the state index
        :param joint: ``(N,)`` the agents' actions
        :return: ``(N,)`` every agent's mean reward ``R^i(s, a)``
        """
        own = self.own_reward[self._agent_index, state, joint]
        coupled = self.pair_reward[np.arange(len(self._pair_i)), state, joint[self._pair_i], joint[self._pair_j]]
        return own + np.bincount(self._pair_i, weights=coupled * self._pair_weight, minlength=self.n_agents)

    def transition_probabilities(self, state: int, joint: np.ndarray) -> np.ndarray:
        """:return: ``(S,)`` ``P(· | s, a)``"""
        logits = self.transition_logits[self._agent_index, state, joint].sum(axis=0) / np.sqrt(self.n_agents)
        weights = np.exp(logits - logits.max())
        return weights / weights.sum()

    def state(self) -> np.int64:
        """The current state index."""
        return np.int64(self._state)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.int64], dict[str, dict[str, Any]]]:
        """Start from a uniformly drawn state; ``seed`` seeds the trajectory (not the instance)."""
        if seed is not None or self._np_random is None:
            self._np_random = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._t = 0
        self._state = int(self._np_random.integers(self.n_states))
        obs = np.int64(self._state)
        return dict.fromkeys(self.agents, obs), {agent: {} for agent in self.agents}

    def step(self, actions: Mapping[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Reward ``R^i(s, a) + U[-0.5, 0.5]``, then ``s' ~ P(· | s, a)``; infos hold ``"team_reward"``."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        if len(actions) != self.n_agents or any(agent not in actions for agent in self.agents):
            raise ValueError(f"expected one action for each of the {self.n_agents} agents, got {len(actions)}")
        joint = np.fromiter((int(actions[agent]) for agent in self.possible_agents), np.int64, self.n_agents)
        if joint.min() < 0 or joint.max() >= self.n_actions:
            raise ValueError(f"actions must lie in [0, {self.n_actions})")
        assert self._np_random is not None
        rewards = self.mean_rewards(self._state, joint) + self._np_random.uniform(-0.5, 0.5, size=self.n_agents)
        p = self.transition_probabilities(self._state, joint)
        drawn = int(np.searchsorted(np.cumsum(p), self._np_random.random(), side="right"))
        self._state = min(drawn, self.n_states - 1)  # guards a draw above a sum that rounds below 1
        self._t += 1
        truncated = self.max_steps is not None and self._t >= self.max_steps
        out = step_output(self.agents, self._state, rewards, truncated)
        if truncated:
            self.agents = []
        return out

    def close(self) -> None:
        """Nothing to release."""


def parallel_env(**kwargs: Any) -> FactoredNetworkedMDP:
    """Make a :class:`FactoredNetworkedMDP` (PettingZoo-style factory)."""
    return FactoredNetworkedMDP(**kwargs)
