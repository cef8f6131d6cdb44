"""The networked random MDP of the linear experiment, with exact evaluation.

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

The module also evaluates policies exactly (pure numpy, vectorised over the ``A^N`` joint actions):
:func:`stationary_distribution`, :func:`average_reward`, :func:`relative_values` (Eq. 2 of the
paper), :func:`truncated_q` (Definition 1, Eq. 4) and :func:`optimal_average_reward` (``J*`` over
all centralised policies). :func:`random_connected_graph` draws the communication network.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import networkx as nx
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

__all__ = [
    "OptimalSolution",
    "RandomNetworkedMDP",
    "RelativeValues",
    "agent_average_rewards",
    "boltzmann_policy_ceiling",
    "average_reward",
    "average_reward_joint",
    "joint_policy_table",
    "optimal_average_reward",
    "optimal_solution",
    "parallel_env",
    "random_connected_graph",
    "relative_values",
    "relative_values_joint",
    "stationary_distribution",
    "stationary_distribution_joint",
    "truncated_q",
    "uniform_policies",
]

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
    :param realisable: make the team reward linear in the joint features (issue 13): after the paper's draws,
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
        team_reward = float(rewards.mean())
        obs = np.int64(self._state)
        agents = self.agents
        out = (
            {agent: obs for agent in agents},
            {agent: float(rewards[i]) for i, agent in enumerate(agents)},
            dict.fromkeys(agents, False),
            dict.fromkeys(agents, truncated),
            {agent: {"team_reward": team_reward} for agent in agents},
        )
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


def parallel_env(**kwargs: Any) -> RandomNetworkedMDP:
    """Make a :class:`RandomNetworkedMDP` (PettingZoo-style factory).

    :param kwargs: constructor arguments of :class:`RandomNetworkedMDP`
    """
    return RandomNetworkedMDP(**kwargs)


# --- exact evaluation ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RelativeValues:
    """Exact average-reward quantities of one policy for the team reward ``r̄``.

    ``v`` and ``q`` are the sums of Eq. 2, ``Σ_t E[r̄_t − J]``. They solve the Poisson equation
    ``Q = r̄ − J + P V``, ``V = Σ_a π Q``, which fixes them only up to a common constant; the sums of
    Eq. 2 are the solution with ``Σ_s d_π(s) V(s) = 0``, the centring used here.

    :param gain: ``J(π)``, the long-run average team reward
    :param stationary: ``d_π``, shape ``(S,)``
    :param v: relative state values ``V(s)``, shape ``(S,)``
    :param q: relative action values ``Q(s, a)`` on the joint action, shape ``(S, A_1, ..., A_N)``
    """

    gain: float
    stationary: np.ndarray
    v: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class OptimalSolution:
    """Optimal average-reward solution over all centralised (joint) policies.

    :param gain: ``J*``
    :param joint_actions: optimal flat joint-action index per state, shape ``(S,)``
    :param actions: the same as per-agent actions, shape ``(S, N)``
    :param policies: the same as N deterministic per-agent tables, shape ``(N, S, A)`` (a
        deterministic joint policy is always a product of deterministic per-agent ones)
    :param bias: relative values ``h`` of the optimal policy, ``J* + h(s) = max_a [r̄(s,a) + P h]``,
        centred by its stationary distribution; shape ``(S,)``
    """

    gain: float
    joint_actions: np.ndarray
    actions: np.ndarray
    policies: np.ndarray
    bias: np.ndarray


def uniform_policies(env: RandomNetworkedMDP) -> list[np.ndarray]:
    """Uniform per-agent policy tables.

    :param env: the MDP
    :return: N arrays of shape ``(S, A)`` filled with ``1/A``
    """
    return [np.full((env.n_states, env.n_actions), 1.0 / env.n_actions) for _ in range(env.n_agents)]


def _check_policies(env: RandomNetworkedMDP, policies: PolicyTables) -> np.ndarray:
    tables = np.asarray(policies, dtype=np.float64)
    expected = (env.n_agents, env.n_states, env.n_actions)
    if tables.shape != expected:
        raise ValueError(f"policies must have shape {expected} (N tables of (S, A)), got {tables.shape}")
    if tables.min() < 0 or not np.allclose(tables.sum(axis=-1), 1.0, atol=1e-8):
        raise ValueError("every policy row pi^i(s, .) must be a probability vector")
    return tables


def _check_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> np.ndarray:
    table = np.asarray(joint_table, dtype=np.float64)
    if table.shape not in [(env.n_states, *env.joint_shape), (env.n_states, env.n_joint_actions)]:
        raise ValueError(
            f"joint_table must have shape {(env.n_states, *env.joint_shape)} or "
            f"{(env.n_states, env.n_joint_actions)}, got {table.shape}"
        )
    flat = table.reshape(env.n_states, env.n_joint_actions)
    if flat.min() < 0 or not np.allclose(flat.sum(axis=-1), 1.0, atol=1e-8):
        raise ValueError("every joint_table row pi(s, .) must be a probability vector")
    return flat


def joint_policy_table(policies: PolicyTables) -> np.ndarray:
    """Joint policy ``π(a|s) = Π_i π^i(a^i|s)`` of independent per-agent policies.

    :param policies: N per-agent tables ``policies[i][s, a^i]``, each of shape ``(S, A)``
    :return: joint probabilities, shape ``(S, A_1, ..., A_N)``
    """
    tables = np.asarray(policies, dtype=np.float64)
    if tables.ndim != 3:
        raise ValueError(f"policies must be N tables of shape (S, A), got an array of shape {tables.shape}")
    n_agents, n_states, _ = tables.shape
    joint = tables[0]
    for i in range(1, n_agents):
        # Outer product over the action axes, state by state: (S, A_1..A_i) x (S, A_{i+1}).
        joint = joint[..., None] * tables[i].reshape((n_states,) + (1,) * i + (-1,))
    return joint


def _stationary(p_pi: np.ndarray) -> np.ndarray:
    # Solve d (P − I) = 0 with Σ d = 1 by replacing one balance equation (unique since P_π > 0).
    n = p_pi.shape[0]
    system = p_pi.T - np.eye(n)
    system[-1] = 1.0
    rhs = np.zeros(n)
    rhs[-1] = 1.0
    d = np.linalg.solve(system, rhs)
    return np.clip(d, 0.0, None) / np.clip(d, 0.0, None).sum()


def _evaluate_flat(env: RandomNetworkedMDP, pi: np.ndarray) -> RelativeValues:
    """Exact evaluation of a flat joint policy ``pi`` of shape ``(S, A^N)``."""
    n = env.n_states
    p_pi = np.einsum("sj,sjt->st", pi, env.transition_flat)
    r_pi = np.einsum("sj,sj->s", pi, env.team_mean_reward_flat)
    d = _stationary(p_pi)
    gain = float(d @ r_pi)
    # (I − P_π + 1 d^T) V = r_π − J has the unique solution with d·V = 0 (d^T times the matrix is d^T).
    v = np.linalg.solve(np.eye(n) - p_pi + np.outer(np.ones(n), d), r_pi - gain)
    q = env.team_mean_reward_flat - gain + env.transition_flat @ v
    return RelativeValues(gain=gain, stationary=d, v=v, q=q.reshape((n, *env.joint_shape)))


def stationary_distribution_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> np.ndarray:
    """Stationary state distribution of a general joint policy.

    :param env: the MDP
    :param joint_table: ``π(a|s)``, shape ``(S, A_1, ..., A_N)`` or flat ``(S, A^N)``
    :return: ``d_π``, shape ``(S,)``
    """
    pi = _check_joint(env, joint_table)
    return _stationary(np.einsum("sj,sjt->st", pi, env.transition_flat))


def stationary_distribution(env: RandomNetworkedMDP, policies: PolicyTables) -> np.ndarray:
    """Stationary state distribution ``d_π`` of independent per-agent policies.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: ``d_π``, shape ``(S,)``
    """
    return stationary_distribution_joint(env, joint_policy_table(_check_policies(env, policies)))


def average_reward_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> float:
    """Long-run average team reward of a general (possibly correlated) joint policy.

    :param env: the MDP
    :param joint_table: ``π(a|s)``, shape ``(S, A_1, ..., A_N)`` or flat ``(S, A^N)``
    :return: ``J(π) = Σ_s d_π(s) Σ_a π(a|s) r̄(s, a)``
    """
    return _evaluate_flat(env, _check_joint(env, joint_table)).gain


def average_reward(env: RandomNetworkedMDP, policies: PolicyTables) -> float:
    """Long-run globally averaged reward ``J(π)`` (Eq. 1) of independent per-agent policies.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: ``J(π) = Σ_s d_π(s) Σ_a π(a|s) r̄(s, a)`` with ``r̄`` the agents' mean of ``mean_reward``
    """
    return average_reward_joint(env, joint_policy_table(_check_policies(env, policies)))


def agent_average_rewards(env: RandomNetworkedMDP, policies: PolicyTables) -> np.ndarray:
    """Each agent's own long-run average reward ``μ^i_π``; their mean is ``J(π)``.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: ``μ_π``, shape ``(N,)``
    """
    pi = joint_policy_table(_check_policies(env, policies)).reshape(env.n_states, env.n_joint_actions)
    d = _stationary(np.einsum("sj,sjt->st", pi, env.transition_flat))
    return np.einsum("s,sj,nsj->n", d, pi, env.mean_reward_flat)


def relative_values_joint(env: RandomNetworkedMDP, joint_table: np.ndarray) -> RelativeValues:
    """Exact relative values (Eq. 2) of a general joint policy; see :class:`RelativeValues`.

    :param env: the MDP
    :param joint_table: ``π(a|s)``, shape ``(S, A_1, ..., A_N)`` or flat ``(S, A^N)``
    """
    return _evaluate_flat(env, _check_joint(env, joint_table))


def relative_values(env: RandomNetworkedMDP, policies: PolicyTables) -> RelativeValues:
    """Exact ``J``, ``d_π``, ``V(s)`` and joint ``Q(s, a)`` (Eq. 2) of independent per-agent policies.

    Centred so that ``Σ_s d_π(s) V(s) = 0``: average-reward values are defined only up to a
    constant, and this choice makes them equal to the sums of Eq. 2.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :return: a :class:`RelativeValues` with ``q`` of shape ``(S, A_1, ..., A_N)`` and ``v`` of ``(S,)``
    """
    return relative_values_joint(env, joint_policy_table(_check_policies(env, policies)))


def truncated_q(env: RandomNetworkedMDP, policies: PolicyTables, values: RelativeValues | None = None) -> np.ndarray:
    """Exact truncated action values ``Q̃^i(s, a^i)`` of Definition 1 (Eq. 4).

    ``Q̃^i(s, a^i) = Σ_{a^{-i}} π^{-i}(a^{-i}|s) Q(s, (a^i, a^{-i}))``: the joint ``Q`` with the other
    agents' actions averaged out under their policies. Same centring as :func:`relative_values`, so
    ``Σ_{a^i} π^i(a^i|s) Q̃^i(s, a^i) = V(s)`` for every agent.

    :param env: the MDP
    :param policies: N per-agent tables of shape ``(S, A)``
    :param values: ``relative_values(env, policies)`` if already computed
    :return: shape ``(N, S, A)``
    """
    tables = _check_policies(env, policies)
    q = (values if values is not None else relative_values(env, tables)).q
    n_agents, n_states, n_actions = tables.shape
    out = np.empty((n_agents, n_states, n_actions))
    for i in range(n_agents):
        weighted = q
        for j in range(n_agents):
            if j != i:
                shape = [n_states] + [1] * n_agents
                shape[1 + j] = n_actions
                weighted = weighted * tables[j].reshape(shape)
        other_axes = tuple(1 + j for j in range(n_agents) if j != i)
        out[i] = weighted.sum(axis=other_axes)
    return out


def optimal_solution(env: RandomNetworkedMDP, max_iterations: int = 1000, tol: float = 1e-10) -> OptimalSolution:
    """Solve the centralised average-reward MDP on the joint action by policy iteration.

    Policy iteration is exact and ends in a few iterations here. Every transition entry is positive,
    so every policy is unichain and the optimal gain ``J*`` is the same from every state.

    :param env: the MDP
    :param max_iterations: cap on improvement steps (a ``RuntimeError`` if reached)
    :param tol: an action is only replaced by one whose value is higher by more than ``tol``, which
        stops ties from cycling
    :return: an :class:`OptimalSolution`
    """
    n_states = env.n_states
    states = np.arange(n_states)
    r = env.team_mean_reward_flat
    actions = r.argmax(axis=1)  # greedy one-step start
    for _ in range(max_iterations):
        pi = np.zeros((n_states, env.n_joint_actions))
        pi[states, actions] = 1.0
        evaluation = _evaluate_flat(env, pi)
        q = r + env.transition_flat @ evaluation.v
        best = q.argmax(axis=1)
        improve = q[states, best] > q[states, actions] + tol
        if not improve.any():
            per_agent = env.joint_action_from_index(actions)
            policies = np.zeros((env.n_agents, n_states, env.n_actions))
            for i in range(env.n_agents):
                policies[i, states, per_agent[:, i]] = 1.0
            return OptimalSolution(
                gain=evaluation.gain,
                joint_actions=actions.copy(),
                actions=per_agent,
                policies=policies,
                bias=evaluation.v,
            )
        actions = np.where(improve, best, actions)
    raise RuntimeError(f"policy iteration did not converge in {max_iterations} iterations")


def boltzmann_policy_ceiling(
    env: RandomNetworkedMDP, steps: int = 1500, lr: float = 0.05, restarts: int = 4, seed: int = 0
) -> tuple[float, np.ndarray]:
    """The best ``J`` of the linear Boltzmann policy class ``π^i(b|s) ∝ exp(θ^i · f^i(s, b))``.

    Exact gradient ascent on ``J(θ)`` (autograd through the stationary distribution), with Adam, from
    ``θ = 0`` and from ``restarts`` random starts; returns the best. ``J`` is not concave in ``θ``, so this is a
    lower bound on the class's supremum, and an upper reference for what a learner on these features can reach.

    :param env: the MDP (its ``policy_features``)
    :param steps: Adam steps per start
    :param lr: Adam's step size
    :param restarts: random starts besides ``θ = 0``
    :param seed: seed of the random starts
    :return: the best ``J`` and its ``θ`` of shape ``(N, L)``
    """
    import torch as th

    features = th.as_tensor(env.policy_features, dtype=th.float64)  # (N, S, A, L)
    transition = th.as_tensor(env.transition_flat, dtype=th.float64)  # (S, A^N, S)
    reward = th.as_tensor(env.team_mean_reward_flat, dtype=th.float64)  # (S, A^N)
    n_states = env.n_states
    ones = th.ones(1, n_states, dtype=th.float64)

    def gain(theta: th.Tensor) -> th.Tensor:
        probs = th.softmax((features * theta[:, None, None, :]).sum(-1), dim=-1)  # (N, S, A)
        joint = probs[0]
        for i in range(1, env.n_agents):
            joint = (joint.unsqueeze(-1) * probs[i].unsqueeze(1)).reshape(n_states, -1)
        p_pi = th.einsum("sj,sjt->st", joint, transition)
        # d (P − I) = 0 with Σ d = 1: replace one balance equation by the normalisation.
        system = th.cat([(p_pi.T - th.eye(n_states, dtype=th.float64))[:-1], ones])
        rhs = th.zeros(n_states, dtype=th.float64)
        rhs[-1] = 1.0
        d = th.linalg.solve(system, rhs)
        return d @ (joint * reward).sum(-1)

    rng = np.random.default_rng(seed)
    shape = env.policy_features.shape[0], env.policy_features.shape[-1]
    best_j, best_theta = -np.inf, np.zeros(shape)
    for start in range(restarts + 1):
        init = np.zeros(shape) if start == 0 else rng.normal(0.0, 1.0, size=shape)
        theta = th.tensor(init, dtype=th.float64, requires_grad=True)
        optimizer = th.optim.Adam([theta], lr=lr)
        for _ in range(steps):
            optimizer.zero_grad()
            (-gain(theta)).backward()
            optimizer.step()
        with th.no_grad():
            j = float(gain(theta))
        if j > best_j:
            best_j, best_theta = j, theta.detach().numpy().copy()
    return best_j, best_theta


def optimal_average_reward(env: RandomNetworkedMDP) -> float:
    """``J*``: the best long-run average team reward over all centralised joint policies.

    :param env: the MDP
    """
    return optimal_solution(env).gain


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
