"""A credit-assignment test bed where the truncated counterfactual advantage is known in closed form.

N agents each have a local state ``s^i`` in ``0..S-1`` that moves by its own Markov chain ``P_i(s' | s)``,
whatever anyone does. Agent i observes ``s^i`` only; the global state is ``(s^1, ..., s^N)``. Its private reward is

``r^i = D_i[s^i] + u_i(s^i, a^i) + w · c_i(s^i, a^{i+1}) + noise``,

- ``D_i[s^i] ~ U[0, value_scale]``: a state value that carries no credit (a critic must learn it, an advantage
  must not depend on it);
- ``u_i``: the own-action term, ``B_i[s, a] ~ U[0, 1]`` for ``Discrete(A)`` actions, ``1 − (a − m_i[s])²`` for
  ``Box([-1, 1])`` actions (``m ~ U[-0.8, 0.8]``);
- the ``"neighbour"`` variant adds a term on the next agent's action (ring order), ``C_i[s, a] ~ U[0, 1]`` or
  ``1 − (a − e_i[s])²``: agent i's action then also pays in agent ``i − 1``'s reward, which independent
  learners on private rewards cannot see;
- ``noise ~ U[-noise, noise]``.

The team reward is ``r̄ = mean_i r^i``. ``horizon=1`` is a bandit (every episode one step, terminated); a longer
horizon truncates the episode there. Because the dynamics ignore the actions, every term that agent i's action
does not touch cancels from Eq. 5's advantage, and what is left is exact:

``Ã^i(s, a^i) = (1/N) (g_i(s, a^i) − Σ_b π^i(b | s^i) g_i(s, b))``, ``g_i(s, b) = u_i(s^i, b) + w c_{i−1}(s^{i−1}, b)``

(:meth:`CreditBed.own_terms`), whatever the discount; the return's advantage ``G − V̄^i(s)`` keeps the other
``N − 1`` agents' terms. Episodes start from the chains' stationary distributions, so the expected team reward per
step of policies that act on ``s^i`` is exact too (:meth:`CreditBed.expected_team_reward`), and so is its optimum.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from sb3_deco_envs.copying import CopiesState

ACTION_TYPES = ("discrete", "box")
COUPLINGS = ("own", "neighbour")


class CreditBed(CopiesState, ParallelEnv, EzPickle):
    """
    :param n_agents: number of agents N (2 or more)
    :param n_states: local states S of every agent
    :param n_actions: actions A of each agent (``action_type="discrete"``)
    :param action_type: ``"discrete"`` (``Discrete(A)``) or ``"box"`` (``Box(-1, 1, (1,))``)
    :param coupling: ``"own"`` (each reward term on one agent's action) or ``"neighbour"`` (plus the next agent's)
    :param coupling_weight: ``w``, the weight of the neighbour term
    :param horizon: steps per episode (1: a bandit)
    :param value_scale: the scale of the credit-free state term ``D``
    :param noise: half-width of the uniform reward noise
    :param seed: seed of the instance (tables and chains)
    """

    metadata: dict[str, Any] = {"render_modes": [], "name": "credit_bed_v0", "is_parallelizable": True}
    info_keys = ("team_reward",)

    def __init__(
        self,
        n_agents: int = 8,
        n_states: int = 3,
        n_actions: int = 4,
        action_type: str = "discrete",
        coupling: str = "own",
        coupling_weight: float = 1.0,
        horizon: int = 1,
        value_scale: float = 1.0,
        noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        EzPickle.__init__(
            self, n_agents, n_states, n_actions, action_type, coupling, coupling_weight, horizon, value_scale, noise,
            seed,
        )  # fmt: skip
        for name, value, least in (("n_agents", n_agents, 2), ("n_states", n_states, 1), ("n_actions", n_actions, 2)):
            if int(value) != value or value < least:
                raise ValueError(f"{name} must be an integer of at least {least}, got {value!r}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")
        if coupling not in COUPLINGS:
            raise ValueError(f"coupling must be one of {COUPLINGS}, got {coupling!r}")
        for name, number in (("coupling_weight", coupling_weight), ("value_scale", value_scale), ("noise", noise)):
            if not np.isfinite(number) or number < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {number!r}")
        self.n_agents, self.n_states, self.n_actions = int(n_agents), int(n_states), int(n_actions)
        self.action_type, self.coupling, self.horizon = action_type, coupling, int(horizon)
        self.weight = float(coupling_weight) if coupling == "neighbour" else 0.0
        self.noise = float(noise)
        rng = np.random.default_rng(seed)
        n, s, a = self.n_agents, self.n_states, self.n_actions
        self.transitions = rng.dirichlet(np.ones(s), size=(n, s))  # (N, S, S): P_i(s' | s)
        self.stationary = np.stack([_stationary(p) for p in self.transitions])  # (N, S)
        self.state_value = rng.uniform(0.0, value_scale, size=(n, s))
        if action_type == "discrete":
            self.own_table = rng.uniform(0.0, 1.0, size=(n, s, a))
            self.neighbour_table = rng.uniform(0.0, 1.0, size=(n, s, a))
            space: gymnasium.spaces.Space = gymnasium.spaces.Discrete(a)
        else:
            self.own_target = rng.uniform(-0.8, 0.8, size=(n, s))
            self.neighbour_target = rng.uniform(-0.8, 0.8, size=(n, s))
            space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self.observation_spaces = {ag: gymnasium.spaces.Discrete(s) for ag in self.possible_agents}
        self.action_spaces = dict.fromkeys(self.possible_agents, space)
        self.state_space = gymnasium.spaces.MultiDiscrete([s] * n)
        self.render_mode = None
        self._np_random: np.random.Generator | None = None
        self._local = np.zeros(n, dtype=np.int64)
        self._t = 0

    def observation_space(self, agent: str) -> gymnasium.spaces.Discrete:
        """:return: ``Discrete(S)``, the agent's local state"""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        """:return: ``Discrete(A)`` or ``Box(-1, 1, (1,))``"""
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ the reward terms, vectorised
    def _term(self, which: str, agents: np.ndarray, local: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``u`` (``which="own"``) or ``c`` (``"neighbour"``) of ``agents`` in ``local`` states, for ``actions``."""
        if self.action_type == "discrete":
            table = self.own_table if which == "own" else self.neighbour_table
            return table[agents, local, actions.astype(np.int64)]
        target = self.own_target if which == "own" else self.neighbour_target
        return 1.0 - (np.clip(actions, -1.0, 1.0) - target[agents, local]) ** 2

    def rewards(self, local: np.ndarray, joint: np.ndarray) -> np.ndarray:
        """
        :param local: ``(N,)`` the local states
        :param joint: ``(N,)`` the actions (indices, or Box values)
        :return: ``(N,)`` the noise-free rewards ``r^i``
        """
        agents = np.arange(self.n_agents)
        out = self.state_value[agents, local] + self._term("own", agents, local, joint)
        if self.weight:
            out = out + self.weight * self._term("neighbour", agents, local, np.roll(joint, -1))
        return out

    def own_terms(self, agent: int, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        ``g_i(s, b) = u_i(s^i, b) + w c_{i−1}(s^{i−1}, b)``: every part of the team's reward sum that agent i's
        action changes (times ``N``, it is Eq. 5's ``Q̃^i(s, b)`` up to terms that do not depend on ``b``).

        :param agent: the agent's index i
        :param states: ``(n, N)`` global states
        :param actions: ``(n, ...)`` candidate actions of agent i, one per state
        """
        states = np.asarray(states, dtype=np.int64)
        actions = np.asarray(actions).reshape(len(states))
        index = np.full(len(states), agent)
        out = self._term("own", index, states[:, agent], actions)
        if self.weight:
            before = (agent - 1) % self.n_agents
            out = out + self.weight * self._term("neighbour", np.full(len(states), before), states[:, before], actions)
        return out

    def expected_neighbour_term(self, agent: int, actions: np.ndarray) -> np.ndarray:
        """:return: ``E_{s ~ d_{i−1}} c_{i−1}(s, b)`` for agent i's candidate actions ``b`` (0 without coupling)"""
        if not self.weight:
            return np.zeros(len(actions))
        before = (agent - 1) % self.n_agents
        d = self.stationary[before]
        values = [self._term("neighbour", np.full(len(actions), before), np.full(len(actions), s), actions) for s in
                  range(self.n_states)]  # fmt: skip
        return self.weight * np.tensordot(d, np.stack(values), axes=1)

    def expected_team_reward(self, policy: Any) -> float:
        """
        :param policy: ``policy(agent, local_state, actions) -> weights`` for Discrete actions (probabilities of
            ``actions = arange(A)``); for Box actions a function ``policy(agent, local_state) -> samples`` of
            actions drawn from agent i's policy in that state (the expectation is their mean)
        :return: the expected team reward per step, ``E[r̄]``, with the states at the chains' stationary law
        """
        total = float(np.sum(self.stationary * self.state_value))
        for i in range(self.n_agents):
            for s in range(self.n_states):
                actions: np.ndarray
                if self.action_type == "discrete":
                    actions = np.arange(self.n_actions)
                    weights = np.asarray(policy(i, s, actions), dtype=np.float64)
                else:
                    actions = np.asarray(policy(i, s), dtype=np.float64).reshape(-1)
                    weights = np.full(len(actions), 1.0 / len(actions))
                g = self._term("own", np.full(len(actions), i), np.full(len(actions), s), actions)
                g = g + self.expected_neighbour_term(i, actions)
                total += self.stationary[i, s] * float(weights @ g)
        return total / self.n_agents

    def best_team_reward(self) -> float:
        """:return: the largest ``E[r̄]`` of policies that act on their own local state"""

        def best(i: int, s: int, *rest: Any) -> np.ndarray:
            actions = self._best_actions(i, s)
            if self.action_type == "box":
                return actions
            return (np.arange(self.n_actions) == actions[0]).astype(np.float64)

        return self.expected_team_reward(best)

    def random_team_reward(self) -> float:
        """:return: ``E[r̄]`` of the uniform random policy"""
        if self.action_type == "discrete":
            return self.expected_team_reward(lambda i, s, actions: np.full(len(actions), 1.0 / self.n_actions))
        grid = (np.arange(2000) + 0.5) / 1000 - 1.0  # midpoint rule on [-1, 1]
        return self.expected_team_reward(lambda i, s: grid)

    def _best_actions(self, agent: int, local: int) -> np.ndarray:
        """:return: the best action of agent i in its local state, as a one-element array"""
        if self.action_type == "discrete":
            actions = np.arange(self.n_actions)
            g = self._term("own", np.full(self.n_actions, agent), np.full(self.n_actions, local), actions)
            return np.array([int(np.argmax(g + self.expected_neighbour_term(agent, actions)))])
        # 1 − (a − m)² + w E[1 − (a − e)²] peaks at the weighted mean of the targets (inside [-1, 1]).
        before = (agent - 1) % self.n_agents
        mean_e = float(self.stationary[before] @ self.neighbour_target[before])
        return np.array([(self.own_target[agent, local] + self.weight * mean_e) / (1.0 + self.weight)])

    # ------------------------------------------------------------------ PettingZoo API
    def state(self) -> np.ndarray:
        """:return: ``(N,)`` every agent's local state"""
        return self._local.copy()

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.int64], dict[str, dict[str, Any]]]:
        """Draw every local state from its chain's stationary law; ``seed`` seeds the trajectory."""
        if seed is not None or self._np_random is None:
            self._np_random = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._t = 0
        self._local = self._draw(self.stationary)
        return self._observations(), {agent: {} for agent in self.agents}

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """The rewards above, then every local state moves by its own chain; infos hold ``"team_reward"``."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        if len(actions) != self.n_agents or any(agent not in actions for agent in self.agents):
            raise ValueError(f"expected one action for each of the {self.n_agents} agents, got {len(actions)}")
        joint = np.array([np.asarray(actions[agent]).reshape(-1)[0] for agent in self.possible_agents])
        if self.action_type == "discrete" and (joint.min() < 0 or joint.max() >= self.n_actions):
            raise ValueError(f"actions must lie in [0, {self.n_actions})")
        assert self._np_random is not None
        rewards = self.rewards(self._local, joint)
        if self.noise:
            rewards = rewards + self._np_random.uniform(-self.noise, self.noise, size=self.n_agents)
        self._local = self._draw(self.transitions[np.arange(self.n_agents), self._local])
        self._t += 1
        terminated = self.horizon == 1
        truncated = not terminated and self._t >= self.horizon
        team_reward = float(rewards.mean())
        out = (
            self._observations(),
            {agent: float(rewards[i]) for i, agent in enumerate(self.agents)},
            dict.fromkeys(self.agents, terminated),
            dict.fromkeys(self.agents, truncated),
            {agent: {"team_reward": team_reward} for agent in self.agents},
        )
        if terminated or truncated:
            self.agents = []
        return out

    def _draw(self, probabilities: np.ndarray) -> np.ndarray:
        """:return: one index per row of ``probabilities`` ``(N, S)``"""
        assert self._np_random is not None
        u = self._np_random.random((len(probabilities), 1))
        return np.minimum((np.cumsum(probabilities, axis=1) < u).sum(axis=1), self.n_states - 1)

    def _observations(self) -> dict[str, np.int64]:
        return {agent: np.int64(self._local[i]) for i, agent in enumerate(self.agents)}

    def close(self) -> None:
        """Nothing to release."""


def _stationary(transitions: np.ndarray) -> np.ndarray:
    """:return: the stationary law of a row-stochastic matrix (its left eigenvector of eigenvalue 1)"""
    values, vectors = np.linalg.eig(transitions.T)
    v = np.real(vectors[:, int(np.argmin(np.abs(values - 1.0)))])
    return v / v.sum()


def parallel_env(**kwargs: Any) -> CreditBed:
    """Make a :class:`CreditBed` (PettingZoo-style factory).

    :param kwargs: constructor arguments of :class:`CreditBed`
    """
    return CreditBed(**kwargs)
