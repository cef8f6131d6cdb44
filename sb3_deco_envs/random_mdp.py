"""The networked random MDP of the linear experiment (its exact analysis is :mod:`sb3_deco_envs.random_mdp_exact`).

This is the test bed of Sec. 5.1 of "Decentralized Counterfactual Multi-Agent Actor-Critic
Algorithms", which follows the setting of Zhang et al., "Fully Decentralized Multi-Agent
Reinforcement Learning with Networked Agents" (ICML 2018, https://arxiv.org/abs/1802.08757).
``N`` agents share one global state ``s``; each picks an action ``a^i`` and receives its own private
reward ``r^i(s, a)``, which depends on the joint action ``a = (a^1, ..., a^N)``. The team's goal is the
long-run average of the mean reward ``r̄ = (1/N) Σ_i r^i``. The task is continuing: it never
terminates.

Parameters (constructor keyword arguments, defaults as in the paper):

- ``n_agents=10`` (N), ``n_states=10`` (S), ``n_actions=2`` (A, per agent);
- ``seed=0``: fixes the MDP instance (every table below). ``reset(seed=...)`` only seeds the
  trajectory (initial state, reward noise, transitions);
- ``max_steps=None``: if set, every agent is truncated at that step; otherwise episodes never end;
- ``policy_feature_dim=6`` (L), ``reward_feature_dim=12`` (K), ``state_feature_dim=5`` (D);
- ``render_mode=None`` (or ``"ansi"``, ``"human"``).

Tables, all drawn once at construction from ``np.random.default_rng(seed)`` in this order
(``A_1 = ... = A_N = A``; flat versions index the joint action by :meth:`joint_action_index`):

- ``transition`` ``(S, A_1, ..., A_N, S)``: ``P(s' | s, a)``, entries ``U[0, 1] + 1e-5`` with each
  row normalised to sum 1. Every entry is positive, so every policy gives an ergodic, aperiodic
  chain (unichain), and the average reward does not depend on the initial state;
- ``mean_reward`` ``(N, S, A_1, ..., A_N)``: ``R^i(s, a) ~ U[0, 4]``, independent across agents.
  The reward agent i receives at step t is ``R^i(s_t, a_t) + U[-0.5, 0.5]``;
- ``policy_features`` ``(N, S, A, L)``: ``f^i(s, a^i) ~ U[0, 1]``, features of the Boltzmann policy
  of agent i on its own action (and of the truncated reward ``R(s, a^i; ζ)``);
- ``reward_features`` ``(S, A_1, ..., A_N, K)``: ``φ(s, a) ~ U[0, 1]`` on the joint action, for the
  global-reward estimator ``R(s, a; λ)`` and joint critics;
- ``state_features`` ``(S, D)``: ``ϕ(s) ~ U[0, 1]``, for state-value critics.

Every agent observes the global state index (``Discrete(S)``); ``state()`` returns it too.

:mod:`sb3_deco_envs.random_mdp_exact` evaluates policies exactly (pure numpy, vectorised over the ``A^N`` joint
actions): ``J(π)``, ``J*``, relative values, the truncated Q of Eq. 4 and the linear-class ceiling.
:func:`random_connected_graph` draws the communication network.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import networkx as nx
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

__all__ = ["RandomNetworkedMDP", "parallel_env", "random_connected_graph"]

# Dense tables hold S * A^N * S transition entries; refuse sizes that would not fit in memory.
_MAX_TABLE_ENTRIES = 50_000_000

PolicyTables = Sequence[np.ndarray] | np.ndarray


class RandomNetworkedMDP(ParallelEnv, EzPickle):
    """The random multi-agent MDP of Sec. 5.1 (after Zhang et al., ICML 2018).

    See the module docstring for the tables and their shapes. The instance is fixed by ``seed``;
    copies made from the constructor kwargs (``EzPickle``) hold identical tables.

    :param n_agents: number of agents N
    :param n_states: number of global states S
    :param n_actions: number of actions A of each agent
    :param seed: seed of the MDP instance (transition, rewards and feature tables)
    :param max_steps: if set, truncate every agent after this many steps; ``None`` never ends
    :param policy_feature_dim: L, size of the policy features ``f(s, a^i)``
    :param reward_feature_dim: K, size of the joint features ``φ(s, a)``
    :param state_feature_dim: D, size of the state features ``ϕ(s)``
    :param render_mode: ``None``, ``"ansi"`` (``render()`` returns a string) or ``"human"`` (prints)
    :param realisable: make the team reward linear in the joint features: after the paper's draws,
        ``r̄`` is replaced by its least-squares projection ``φ(s, a)·w*`` onto the span of ``φ`` and every agent's
        ``R^i`` is shifted by the same ``(φ·w* − r̄)``, so the agents' rewards still differ (by exactly what they
        differed before) while their mean is realisable by a linear estimator, ``w*`` (``reward_weights``) being a
        perfect consensus point. The rewards may leave ``[0, 4]``. ``False`` (default) is the paper's instance
    """

    metadata: dict[str, Any] = {
        "render_modes": ["ansi", "human"],
        "name": "random_networked_mdp_v0",
        "is_parallelizable": True,
    }

    def __init__(
        self,
        n_agents: int = 10,
        n_states: int = 10,
        n_actions: int = 2,
        seed: int = 0,
        max_steps: int | None = None,
        policy_feature_dim: int = 6,
        reward_feature_dim: int = 12,
        state_feature_dim: int = 5,
        render_mode: str | None = None,
        realisable: bool = False,
    ) -> None:
        EzPickle.__init__(
            self,
            n_agents=n_agents,
            n_states=n_states,
            n_actions=n_actions,
            seed=seed,
            max_steps=max_steps,
            policy_feature_dim=policy_feature_dim,
            reward_feature_dim=reward_feature_dim,
            state_feature_dim=state_feature_dim,
            render_mode=render_mode,
            realisable=realisable,
        )
        for name, value in [
            ("n_agents", n_agents),
            ("n_states", n_states),
            ("n_actions", n_actions),
            ("policy_feature_dim", policy_feature_dim),
            ("reward_feature_dim", reward_feature_dim),
            ("state_feature_dim", state_feature_dim),
        ]:
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps must be None or a positive integer, got {max_steps!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        n_joint = int(n_actions) ** int(n_agents)
        if n_states * n_joint * max(n_states, n_agents, reward_feature_dim) > _MAX_TABLE_ENTRIES:
            raise ValueError(
                f"n_states={n_states}, n_agents={n_agents}, n_actions={n_actions} need dense tables over "
                f"{n_joint} joint actions, which is too large"
            )

        self.n_agents = int(n_agents)
        self.n_states = int(n_states)
        self.n_actions = int(n_actions)
        self.n_joint_actions = n_joint
        self.joint_shape: tuple[int, ...] = (self.n_actions,) * self.n_agents
        self.mdp_seed = seed
        self.max_steps = max_steps
        self.policy_feature_dim = int(policy_feature_dim)
        self.reward_feature_dim = int(reward_feature_dim)
        self.state_feature_dim = int(state_feature_dim)
        self.render_mode = render_mode

        S, N, A, J = self.n_states, self.n_agents, self.n_actions, n_joint
        rng = np.random.default_rng(seed)
        # The draw order is part of the instance definition: changing it changes every seed's MDP.
        transition = rng.uniform(0.0, 1.0, size=(S, J, S)) + 1e-5
        transition /= transition.sum(axis=-1, keepdims=True)
        self.transition: np.ndarray = transition.reshape((S, *self.joint_shape, S))
        self.mean_reward: np.ndarray = rng.uniform(0.0, 4.0, size=(N, S, *self.joint_shape))
        self.policy_features: np.ndarray = rng.uniform(0.0, 1.0, size=(N, S, A, self.policy_feature_dim))
        self.reward_features: np.ndarray = rng.uniform(0.0, 1.0, size=(S, *self.joint_shape, self.reward_feature_dim))
        self.state_features: np.ndarray = rng.uniform(0.0, 1.0, size=(S, self.state_feature_dim))
        self.realisable = bool(realisable)
        #: ``w*`` with ``r̄(s, a) = φ(s, a)·w*`` exactly (``realisable=True``), else None.
        self.reward_weights: np.ndarray | None = None
        if self.realisable:
            phi = self.reward_features.reshape(S * J, self.reward_feature_dim)
            team = self.mean_reward.reshape(N, S * J).mean(axis=0)
            weights = np.linalg.lstsq(phi, team, rcond=None)[0]
            shift = (phi @ weights - team).reshape(S, *self.joint_shape)
            self.mean_reward = self.mean_reward + shift[None]
            self.reward_weights = weights

        # Flat views (joint action as one index, C order: agent_0 is the most significant digit).
        self.transition_flat: np.ndarray = transition
        self.mean_reward_flat: np.ndarray = self.mean_reward.reshape(N, S, J)
        self.team_mean_reward: np.ndarray = self.mean_reward.mean(axis=0)  # r̄(s, a), (S, A_1..A_N)
        self.team_mean_reward_flat: np.ndarray = self.team_mean_reward.reshape(S, J)
        self.reward_features_flat: np.ndarray = self.reward_features.reshape(S, J, self.reward_feature_dim)
        # Sampling s' by inverse CDF is much faster per step than rng.choice(p=...).
        self._transition_cdf = np.cumsum(transition, axis=-1)

        self.possible_agents: list[str] = [f"agent_{i}" for i in range(N)]
        self.agents: list[str] = []
        self.observation_spaces = {a: gymnasium.spaces.Discrete(S) for a in self.possible_agents}
        self.action_spaces = {a: gymnasium.spaces.Discrete(A) for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Discrete(S)

        self._np_random: np.random.Generator | None = None
        self._state = 0
        self._t = 0
        self._last_rewards: np.ndarray | None = None

    # --- spaces -----------------------------------------------------------------------------------

    def observation_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """The global state index, ``Discrete(n_states)`` (the same object on every call)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """``Discrete(n_actions)`` (the same object on every call)."""
        return self.action_spaces[agent]

    # --- joint-action indexing --------------------------------------------------------------------

    def joint_action_index(self, actions: Mapping[str, int] | Sequence[int] | np.ndarray) -> int | np.ndarray:
        """Flat index of a joint action into the ``A^N`` axis of the ``*_flat`` tables.

        :param actions: a dict ``agent -> action``, or per-agent actions in agent order with shape
            ``(N,)`` or ``(..., N)`` for a batch
        :return: an ``int`` for one joint action, else an integer array of shape ``(...)``
        """
        if isinstance(actions, Mapping):
            actions = [actions[agent] for agent in self.possible_agents]
        arr = np.asarray(actions, dtype=np.int64)
        if arr.shape[-1:] != (self.n_agents,):
            raise ValueError(f"expected actions with last axis of size {self.n_agents}, got shape {arr.shape}")
        index = np.ravel_multi_index(tuple(np.moveaxis(arr, -1, 0)), self.joint_shape)
        return int(index) if arr.ndim == 1 else np.asarray(index, dtype=np.int64)

    def joint_action_from_index(self, index: int | np.ndarray) -> np.ndarray:
        """Inverse of :meth:`joint_action_index`: per-agent actions, shape ``(N,)`` or ``(..., N)``.

        :param index: flat joint-action index (or array of them)
        """
        return np.stack(np.unravel_index(np.asarray(index, dtype=np.int64), self.joint_shape), axis=-1)

    # --- PettingZoo API ---------------------------------------------------------------------------

    def state(self) -> np.int64:
        """The current global state index."""
        return np.int64(self._state)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.int64], dict[str, dict[str, Any]]]:
        """Start an episode from a uniformly drawn state.

        :param seed: seeds the trajectory RNG (not the MDP instance, which ``seed`` in the
            constructor fixes); ``None`` keeps the current RNG (fresh entropy on first use)
        :param options: unused
        :return: observations and (empty) infos for every agent
        """
        if seed is not None or self._np_random is None:
            self._np_random = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._t = 0
        self._state = int(self._np_random.integers(self.n_states))
        self._last_rewards = None
        obs = np.int64(self._state)
        return {agent: obs for agent in self.agents}, {agent: {} for agent in self.agents}

    def step(
        self, actions: Mapping[str, int]
    ) -> tuple[
        dict[str, np.int64],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Apply the joint action; reward ``r^i_t = R^i(s_t, a_t) + U[-0.5, 0.5]``, then ``s_{t+1} ~ P``.

        :param actions: one action for every live agent
        :return: observations, rewards, terminations (always ``False``), truncations (``True`` at
            ``max_steps``) and infos; each info holds ``"team_reward"``, the mean of this step's rewards
        """
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [agent for agent in self.agents if agent not in actions]
        if missing or len(actions) != len(self.agents):
            raise ValueError(f"expected one action for each of {self.agents}, got keys {list(actions)}")
        joint = np.array([int(actions[agent]) for agent in self.possible_agents], dtype=np.int64)
        if joint.min() < 0 or joint.max() >= self.n_actions:
            raise ValueError(f"actions must lie in [0, {self.n_actions}), got {joint.tolist()}")
        assert self._np_random is not None  # set by reset()
        j = int(np.ravel_multi_index(tuple(joint), self.joint_shape))
        s = self._state

        noise = self._np_random.uniform(-0.5, 0.5, size=self.n_agents)
        rewards = self.mean_reward_flat[:, s, j] + noise
        u = self._np_random.random()
        next_state = int(np.searchsorted(self._transition_cdf[s, j], u, side="right"))
        self._state = min(next_state, self.n_states - 1)  # guards u above a CDF that rounds below 1
        self._t += 1
        self._last_rewards = rewards

        truncated = self.max_steps is not None and self._t >= self.max_steps
        out = step_output(self.agents, self._state, rewards, truncated)
        if truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return out

    def render(self) -> str | None:
        """Describe the current step: ``"ansi"`` returns the text, ``"human"`` prints it."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='ansi' or 'human'")
            return None
        text = f"t={self._t} state={self._state}"
        if self._last_rewards is not None:
            text += f" team_reward={self._last_rewards.mean():.3f}"
        if self.render_mode == "ansi":
            return text
        print(text)
        return None

    def close(self) -> None:
        """Nothing to release."""


def step_output(
    agents: list[str], state: int, rewards: np.ndarray, truncated: bool
) -> tuple[dict[str, np.int64], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
    """
    A networked MDP's step result: every agent observes the state index; infos hold ``"team_reward"``.

    :param agents: the live agents
    :param state: the next state
    :param rewards: ``(N,)`` this step's rewards, in agent order
    :param truncated: whether the episode ends here (by its step limit; these tasks never terminate)
    """
    obs = np.int64(state)
    team_reward = float(rewards.mean())
    return (
        dict.fromkeys(agents, obs),
        {agent: float(rewards[i]) for i, agent in enumerate(agents)},
        dict.fromkeys(agents, False),
        dict.fromkeys(agents, truncated),
        {agent: {"team_reward": team_reward} for agent in agents},
    )


def parallel_env(**kwargs: Any) -> RandomNetworkedMDP:
    """Make a :class:`RandomNetworkedMDP` (PettingZoo-style factory).

    :param kwargs: constructor arguments of :class:`RandomNetworkedMDP`
    """
    return RandomNetworkedMDP(**kwargs)


# --- communication network ----------------------------------------------------------------------------


def random_connected_graph(
    n_agents: int, connectivity: float, seed: int | None = None, max_tries: int = 1000
) -> nx.Graph:
    """A random connected communication graph on nodes ``0..N-1``.

    Each of the ``N(N-1)/2`` edges is present independently with probability ``connectivity``
    (Erdős–Rényi ``G(N, p)``; Zhang et al. use ``p = 4/N``). The graph is redrawn until it is
    connected. After ``max_tries`` disconnected draws (e.g. a tiny ``p``), the last draw is patched:
    each component is joined to an earlier one by one edge between random members, which adds the
    fewest edges that connect it.

    :param n_agents: number of nodes N
    :param connectivity: edge probability in ``[0, 1]``
    :param seed: seed of the draws
    :param max_tries: number of draws before patching
    :return: a connected ``networkx.Graph`` with nodes ``0..N-1``
    """
    if n_agents < 1:
        raise ValueError(f"n_agents must be positive, got {n_agents}")
    if not 0.0 <= connectivity <= 1.0:
        raise ValueError(f"connectivity must lie in [0, 1], got {connectivity}")
    rng = np.random.default_rng(seed)
    rows, cols = np.triu_indices(n_agents, k=1)
    graph = nx.Graph()
    for _ in range(max(1, max_tries)):
        present = rng.random(rows.size) < connectivity
        graph = nx.Graph()
        graph.add_nodes_from(range(n_agents))
        graph.add_edges_from(zip(rows[present].tolist(), cols[present].tolist(), strict=True))
        if nx.is_connected(graph):
            return graph
    components = [sorted(c) for c in nx.connected_components(graph)]
    for k in range(1, len(components)):
        earlier = components[int(rng.integers(k))]
        graph.add_edge(int(rng.choice(earlier)), int(rng.choice(components[k])))
    return graph
