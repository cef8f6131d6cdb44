"""MPE Cooperative Spread (``mpe2.simple_spread_v4``; ``_v3`` before mpe2 1.2) with a choice of reward split (Sec. 5.2).

``N`` agents move in the plane and should cover ``N`` landmarks while avoiding each other. This module
wraps mpe2's ``simple_spread_v4.parallel_env`` as a PettingZoo ``ParallelEnv`` whose per-agent
rewards can be made *private*, so that no single agent's reward is the team objective, as the networked
setting of the paper assumes.

Notation, at the world state reached by a step (the positions mpe2 itself scores): ``lr`` is
``local_ratio``; ``d(x, y)`` the Euclidean distance; ``a_j`` agent ``j`` and ``l_k`` landmark ``k``;
``c_i`` the number of *other* agents colliding with agent ``i`` (``d(a_i, a_j) < size_i + size_j``,
i.e. ``< 0.3``; an agent never collides with itself, and a colliding pair costs each of its two agents
``-1``); ``G = -sum_k min_j d(l_k, a_j)`` mpe2's global coverage reward.

Reward modes (``reward_mode``):

- ``"shared"``: mpe2's rewards unchanged, ``r_i = (1 - lr) * G - lr * c_i``. Every agent gets the same
  coverage term; only the collision term differs.
- ``"private"`` (default): the coverage term is split by landmark, agent ``i`` owning landmark ``i``:
  ``r_i = -N * (1 - lr) * min_j d(l_i, a_j) - lr * c_i``. Summing over ``i`` gives back ``N * (1 - lr) * G``,
  so ``mean_i r_i`` equals mpe2's mean reward at every step, but an agent's own reward only tells it about
  one landmark. Needs as many landmarks as agents (Spread has that).
- ``"nearest"``: the paper's literal wording, ``r_i = -min_k d(a_i, l_k) - c_i``: the agent's distance to
  its own closest landmark and ``-1`` per collision (no ``local_ratio`` weighting). Its mean is *not*
  mpe2's objective (all agents may crowd one landmark), which is why ``"team_reward"`` is reported.

With mpe2's ``curriculum=True`` in stage 0, mpe2 drops the collision penalty; all three modes then take
``c_i = 0`` because the collision term is read from mpe2's scenario.

Parameters (keywords; defaults follow the paper): ``N=4`` agents and landmarks, ``local_ratio=0.5``,
``max_cycles=30`` steps per episode (then every agent is truncated), ``continuous_actions=False``
(``Discrete(5)``: no-op, left, right, down, up; ``True`` gives ``Box(0, 1, (5,))``),
``reward_mode="private"``, ``render_mode=None``; any other keyword (``dynamic_rescaling``,
``curriculum``, ``terminate_on_success``, ``benchmark_data``, ...) goes to mpe2 unchanged.

Observations, for ``N=4`` 24 float32 per agent: own velocity (2), own position (2), the 4 landmarks'
positions relative to the agent (8), the 3 other agents' relative positions in agent order (6) and their
communication (6, always zero since Spread agents are silent). :meth:`PrivateSpread.state` is the
concatenation of all agents' observations in ``possible_agents`` order (96 floats for ``N=4``).

Per-step ``infos[agent]`` (same values for every agent, added to whatever mpe2 puts there):

- ``"team_reward"``: the mean over agents of mpe2's own (``"shared"``) rewards at that step, in every
  mode, so a policy trained under ``"nearest"`` is still scored on the standard objective;
- ``"occupied_landmarks"``: landmarks with some agent closer than 0.1, mpe2's own capture radius
  (``Scenario.CAPTURE_RADIUS``, used by its ``benchmark_data`` and ``terminate_on_success``); the
  sum of sizes (0.2) would count an agent merely touching a landmark;
- ``"collisions"``: colliding agent pairs at that step (counted even when a curriculum mutes the penalty).

The *team return* of an episode is ``sum_t mean_i r_i(t)``. In ``"shared"`` and ``"private"`` mode (and
for ``"team_reward"`` in any mode) it is ``sum_t [(1 - lr) * G(t) - lr * mean_i c_i(t)]``, in units of
(weighted) negative distance in mpe2's world coordinates, where spawns are uniform in ``[-1, 1]^2``;
0 would mean every landmark covered exactly at every step with no collision. Measured for the uniform
random policy with the defaults (``N=4``, ``T=30``, discrete actions; episode ``s`` = ``reset(seed=s)`` with
actions drawn from ``np.random.default_rng(s)``, ``s = 0..99``): **-38.5 +- 9.4** (mean +- std over the 100
episodes; standard error of the mean 0.9, and other action streams give means from -38.1 to -39.6).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle

try:
    from mpe2 import simple_spread_v3 as mpe_spread
except ImportError:  # mpe2 >= 1.2 renamed it; the world and rewards are unchanged (see NOTES.md)
    from mpe2 import simple_spread_v4 as mpe_spread  # type: ignore[no-redef]
from pettingzoo import ParallelEnv

REWARD_MODES: tuple[str, ...] = ("shared", "private", "nearest")


class PrivateSpread(ParallelEnv, EzPickle):
    """Cooperative Spread with ``"shared"``, ``"private"`` or ``"nearest"`` rewards (see the module doc).

    :param N: number of agents, and of landmarks.
    :param local_ratio: weight of the collision term; the coverage term gets ``1 - local_ratio``.
    :param max_cycles: steps per episode before every agent is truncated.
    :param continuous_actions: ``Box(0, 1, (5,))`` actions instead of ``Discrete(5)``.
    :param reward_mode: ``"shared"``, ``"private"`` or ``"nearest"``.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"``, passed to mpe2.
    :param fast_step: step mpe2's ``SimpleEnv`` in one pass instead of through PettingZoo's AEC-to-parallel
        round trip (:meth:`_mpe_step`); the results are mpe2's to the bit (tested), ~1.5× faster. ``False`` uses
        ``mpe2.simple_spread.parallel_env().step`` itself.
    :param mpe_kwargs: further keywords for mpe2's ``simple_spread_v4.parallel_env``.
    """

    # The team code may then build the global state from the observations it already holds.
    state_is_concat_obs = True
    #: The numeric infos evaluation records per episode (``sb3_deco.common.team.evaluation.run_episodes``).
    info_keys = ("occupied_landmarks", "collisions")

    def __init__(
        self,
        N: int = 4,
        local_ratio: float = 0.5,
        max_cycles: int = 30,
        continuous_actions: bool = False,
        reward_mode: str = "private",
        render_mode: str | None = None,
        fast_step: bool = True,
        **mpe_kwargs: Any,
    ) -> None:
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        EzPickle.__init__(
            self,
            N=N,
            local_ratio=local_ratio,
            max_cycles=max_cycles,
            continuous_actions=continuous_actions,
            reward_mode=reward_mode,
            render_mode=render_mode,
            fast_step=fast_step,
            **mpe_kwargs,
        )
        self.reward_mode = reward_mode
        self.local_ratio = float(local_ratio)
        self._env = mpe_spread.parallel_env(
            N=N,
            local_ratio=local_ratio,
            max_cycles=max_cycles,
            continuous_actions=continuous_actions,
            render_mode=render_mode,
            **mpe_kwargs,
        )
        # The mpe2 SimpleEnv below the AEC wrappers holds the world and the scenario's reward terms.
        self._raw = self._env.unwrapped
        world = self._raw.world
        if reward_mode == "private" and len(world.landmarks) != len(world.agents):
            raise ValueError("reward_mode='private' needs as many landmarks as agents")
        self.possible_agents = list(self._env.possible_agents)
        self.metadata = self._env.metadata
        self.render_mode = render_mode
        self.state_space = self._env.state_space
        # Fixed per world: what each step's reward computation reads (sizes and collide flags never change).
        self._n = len(world.agents)
        self._sizes = [float(a.size) for a in world.agents]
        self._collide = [bool(a.collide) for a in world.agents]
        # Rendering to a window happens inside mpe2's per-agent step, so that mode keeps mpe2's own path.
        self.fast_step = bool(fast_step) and render_mode != "human"
        self._action_spaces = {a: self._env.action_space(a) for a in self.possible_agents}
        self._discrete_n = {
            a: int(sp.n) for a, sp in self._action_spaces.items() if isinstance(sp, gymnasium.spaces.Discrete)
        }

    @property
    def agents(self) -> list[str]:
        """Agents still acting in the current episode (empty once it has ended)."""
        return self._env.agents

    @property
    def max_cycles(self) -> int:
        """Steps per episode; setting it changes the wrapped mpe2 env's limit too."""
        return self._raw.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._raw.max_cycles = int(value)

    @property
    def world(self) -> Any:
        """The mpe2 ``World`` (agent and landmark states), read-only use intended."""
        return self._raw.world

    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        """
        :param agent: agent name
        :return: its observation space (the same object on every call).
        """
        return self._env.observation_space(agent)

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        """
        :param agent: agent name
        :return: its action space (the same object on every call).
        """
        return self._env.action_space(agent)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode.

        :param seed: seeds mpe2's generator for the spawn positions (``None`` continues its stream).
        :param options: passed to mpe2 (unused by Spread).
        :return: observations and (mpe2's, empty) infos per agent.
        """
        obs, infos = self._env.reset(seed=seed, options=options)
        return obs, {agent: dict(info) for agent, info in infos.items()}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Advance the world one step with every live agent's action.

        :param actions: action per live agent.
        :return: observations, rewards (Python floats, per ``reward_mode``), terminations, truncations and
            infos (with ``"team_reward"``, ``"occupied_landmarks"``, ``"collisions"``).
        """
        # mpe2's own path for what it reports (a step before reset or after the episode ended).
        ready = self._env.aec_env._has_reset and self._raw.agents == self.possible_agents
        step = self._mpe_step if self.fast_step and ready else self._env.step
        obs, shared, terminations, truncations, infos = step(actions)
        shared = {agent: float(r) for agent, r in shared.items()}
        world, n = self._raw.world, self._n
        # Plain floats: for a handful of entities, Python arithmetic is several times faster than numpy calls
        # on tiny arrays, and sqrt(dx*dx + dy*dy) rounds exactly as mpe2's np.sqrt(np.sum(np.square(delta))).
        xy = [(float(p[0]), float(p[1])) for p in (e.state.p_pos for e in world.entities)]
        agents_xy, landmarks_xy = xy[:n], xy[n:]
        # dist[k][j] = d(landmark k, agent j)
        dist = [
            [math.sqrt((lx - ax) * (lx - ax) + (ly - ay) * (ly - ay)) for ax, ay in agents_xy]
            for lx, ly in landmarks_xy
        ]
        # Agent pairs in contact, as mpe2's is_collision decides (sum of sizes); an agent never touches itself.
        contacts = [0] * n
        collisions = 0
        for i in range(n):
            (xi, yi), size_i = agents_xy[i], self._sizes[i]
            for j in range(i + 1, n):
                xj, yj = agents_xy[j]
                if math.sqrt((xi - xj) * (xi - xj) + (yi - yj) * (yi - yj)) < size_i + self._sizes[j]:
                    contacts[i] += 1
                    contacts[j] += 1
                    collisions += 1

        if self.reward_mode == "shared":
            rewards = shared
        else:
            scenario = self._raw.scenario
            # mpe2's local term: -1 per other agent in collision (0 under a muting curriculum stage).
            penalty_on = (not scenario.curriculum) or scenario.CURRICULUM_STAGES[scenario.curriculum_stage][
                "collision_penalty"
            ]
            local = [-float(c) if self._collide[i] and penalty_on else -0.0 for i, c in enumerate(contacts)]
            index = self._raw._index_map
            if self.reward_mode == "private":
                scale = -n * (1.0 - self.local_ratio)  # agent i owns landmark i
                rewards = {a: scale * min(dist[index[a]]) + self.local_ratio * local[index[a]] for a in shared}
            else:  # "nearest"
                rewards = {a: -min(row[index[a]] for row in dist) + local[index[a]] for a in shared}

        team_reward = sum(shared.values()) / len(shared) if shared else 0.0
        occupied = sum(min(row) < self._raw.scenario.CAPTURE_RADIUS for row in dist)
        extra = {"team_reward": team_reward, "occupied_landmarks": occupied, "collisions": collisions}
        infos = {agent: {**infos.get(agent, {}), **extra} for agent in shared}
        return obs, rewards, terminations, truncations, infos

    def _mpe_step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """
        What ``mpe2.simple_spread.parallel_env().step`` does, in one pass over mpe2's own ``SimpleEnv``.

        PettingZoo's AEC-to-parallel wrapper steps the AEC env once per agent: it reads ``last()`` (which computes
        that agent's observation, then thrown away) and goes through two checking wrappers per agent, and the
        world moves only at the last agent. Here every action is checked as ``AssertOutOfBoundsWrapper`` checks it,
        stored as ``SimpleEnv.step`` stores it, the world stepped once with mpe2's ``_execute_world_step``, each
        observation computed once, and the AEC bookkeeping (agent selector, rewards, cumulative rewards, ended
        agents' removal) left as mpe2 leaves it. It reads mpe2 1.1–1.2's internals; ``fast_step=False`` is the
        reference, and the tests compare the two step by step.
        """
        raw = self._raw
        for agent in raw.agents:
            action = actions[agent]
            n = self._discrete_n.get(agent)
            valid = (type(action) is int and 0 <= action < n) if n is not None else False
            if not valid and not self._action_spaces[agent].contains(action):
                raise AssertionError("action is not in action space")  # AssertOutOfBoundsWrapper's message
            raw.current_actions[raw._index_map[agent]] = action
            raw.agent_selection = raw._agent_selector.next()
        raw._execute_world_step()
        raw.steps += 1
        is_terminal = getattr(raw.scenario, "is_terminal", None)  # mpe2 1.2 checks success before the time limit
        if is_terminal is not None and is_terminal(raw.world):
            for agent in raw.agents:
                raw.terminations[agent] = True
        elif raw.steps >= raw.max_cycles:
            for agent in raw.agents:
                raw.truncations[agent] = True
        # The wrapper sums the agents' per-step rewards from an int 0 (the earlier per-agent steps clear them).
        rewards = {agent: 0 + raw.rewards[agent] for agent in raw.agents}
        raw._cumulative_rewards = dict(rewards)
        terminations, truncations, infos = dict(raw.terminations), dict(raw.truncations), dict(raw.infos)
        observations = {agent: raw.observe(agent) for agent in raw.agents}
        aec = self._env.aec_env
        aec._has_updated = True
        while raw.agents and (raw.terminations[raw.agent_selection] or raw.truncations[raw.agent_selection]):
            aec.step(None)  # mpe2 removes the ended agents, as the wrapper has it do
        self._env.agents = raw.agents
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """:return: the global state, all observations concatenated in ``possible_agents`` order (float32)."""
        return self._env.state()

    def render(self) -> np.ndarray | None:
        """:return: an RGB frame in ``"rgb_array"`` mode, else ``None``."""
        return self._env.render()

    def close(self) -> None:
        """Release mpe2's pygame resources."""
        self._env.close()


def parallel_env(**kwargs: Any) -> PrivateSpread:
    """Build a :class:`PrivateSpread`.

    :param kwargs: keywords of :class:`PrivateSpread` (``N``, ``local_ratio``, ``max_cycles``,
        ``continuous_actions``, ``reward_mode``, ``render_mode``, and mpe2's others).
    :return: the environment.
    """
    return PrivateSpread(**kwargs)
