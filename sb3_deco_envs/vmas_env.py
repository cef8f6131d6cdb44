"""VMAS scenarios as batched envs for :class:`~sb3_deco.DecoTeam` (``pip install sb3_deco[vmas]``).

VMAS (Bettini et al., "VMAS: A Vectorized Multi-Agent Simulator for Collective Robot Learning", DARS 2022) steps
all copies of a scenario at once with torch tensors. :class:`VmasEnv` gives it the batched interface of
:mod:`sb3_deco.common.vec_env.batched` (agent -> ``(num_envs, ...)`` numpy arrays; copies that end are reset, and
``infos["final_obs"]`` holds a row per copy, the last observation of each copy that ended), so a team trains on it
without one PettingZoo env per copy::

    env = VmasEnv("balance", num_envs=8, max_steps=100)  # balance has 3 agents by default
    team = DecoTeam(VDeco, env, graph=nx.cycle_graph(len(env.possible_agents)), seed=0)

Notes:

- Tested at their defaults (``tests/test_vmas.py``, ``tests/test_zoo.py``): ``balance``, ``navigation``,
  ``transport``, ``wheel`` and ``simple_spread`` (VMAS's port of MPE's Spread).
- Spaces are converted from VMAS's ``gym`` spaces to ``gymnasium``'s (``Box`` and ``Discrete``).
- VMAS's ``done`` ends all agents of a copy together (terminated by the scenario, truncated at ``max_steps``), as
  the team requires; copies end at different steps where the scenario terminates (a package falls in
  ``balance``). Without ``max_steps`` most scenarios never end: give one.
- ``reset(seed=s)`` resets copy ``k`` from seed ``s + k``, as a one-copy env reset with ``s + k`` starts (tested),
  like the team's other envs. VMAS keeps its own random state, apart from torch's and numpy's global streams.
- :meth:`VmasEnv.make_parallel_env` is a one-copy PettingZoo ``ParallelEnv`` twin, for evaluation and rendering:
  ``render_mode="rgb_array"`` draws with VMAS's pyglet renderer, headless through EGL where no display is set.
  The command line renders a team trained on the twin (``sb3-deco train --env sb3_deco_envs.vmas_env:VmasParallelEnv
  --env-kwargs scenario:balance``, then ``sb3-deco render``).
- Each agent's reward is its own VMAS reward; in scenarios with a shared reward all agents get the same one, and
  ``r̄`` is that reward.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv

try:
    import vmas
except ImportError as exc:  # pragma: no cover - only without the extra
    raise ImportError("sb3_deco_envs.vmas_env needs VMAS: pip install 'sb3_deco[vmas]' (or pip install vmas)") from exc


def to_gymnasium(space: Any) -> spaces.Space:
    """:return: the gymnasium twin of a VMAS (``gym``) ``Box`` or ``Discrete`` space"""
    kind = type(space).__name__
    if kind == "Box":
        return spaces.Box(np.asarray(space.low), np.asarray(space.high), space.shape, np.float32)
    if kind == "Discrete":
        return spaces.Discrete(int(space.n))
    raise ValueError(f"VMAS space {space} is not supported (Box or Discrete only)")


class VmasEnv:
    """
    A VMAS scenario stepped as one batch of ``num_envs`` copies, with the batched-env interface.

    :param scenario: a VMAS scenario name (``"balance"``, ``"navigation"``, ``"transport"``, ``"wheel"``,
        ``"simple_spread"``, ...) or class
    :param num_envs: number of copies
    :param max_steps: episode horizon (truncation); most scenarios need one
    :param continuous_actions: VMAS's continuous (``Box``) or discrete actions
    :param seed: seed of VMAS's construction (the team's first ``reset(seed=...)`` reseeds every copy)
    :param scenario_kwargs: keywords of the scenario (e.g. ``n_agents=4``)
    """

    is_batched = True
    metadata: dict[str, Any] = {"name": "vmas", "render_modes": [], "is_parallelizable": True}
    render_mode = None  # render through make_parallel_env(render_mode="rgb_array")

    def __init__(
        self,
        scenario: Any,
        num_envs: int = 8,
        max_steps: int | None = 100,
        continuous_actions: bool = True,
        seed: int | None = None,
        **scenario_kwargs: Any,
    ):
        self.scenario, self.num_envs, self.max_steps = scenario, int(num_envs), max_steps
        self.continuous_actions, self.scenario_kwargs = continuous_actions, scenario_kwargs
        self._env = vmas.make_env(
            scenario,
            num_envs=self.num_envs,
            device="cpu",
            continuous_actions=continuous_actions,
            max_steps=max_steps,
            seed=seed,
            terminated_truncated=True,
            **scenario_kwargs,
        )
        self.possible_agents = [agent.name for agent in self._env.agents]
        self.agents = list(self.possible_agents)
        self._obs_spaces = {a: to_gymnasium(sp) for a, sp in zip(self.agents, self._env.observation_space, strict=True)}
        self._act_spaces = {a: to_gymnasium(sp) for a, sp in zip(self.agents, self._env.action_space, strict=True)}

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    def _numpy(self, tensors: list[th.Tensor]) -> dict[str, np.ndarray]:
        return {a: t.detach().cpu().numpy().astype(np.float32) for a, t in zip(self.agents, tensors, strict=True)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """
        :param seed: copy ``k`` is reset from seed ``seed + k``; None continues VMAS's random state
        :param options: unused
        :return: agent -> ``(num_envs, obs_dim)`` observations, and empty infos
        """
        if seed is None:
            return self._numpy(self._env.reset()), {}
        for k in range(self.num_envs):
            self._env.seed(int(seed) + k)
            self._env.reset_at(k, return_observations=False)
        return self._numpy(self._observations()), {}

    def _observations(self) -> list[th.Tensor]:
        return self._env.get_from_scenario(get_observations=True, get_rewards=False, get_infos=False, get_dones=False)[
            0
        ]

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """
        :param actions: agent -> ``(num_envs, act_dim)`` (Box) or ``(num_envs,)`` (Discrete) actions
        :return: obs, rewards, terminations, truncations (agent -> ``(num_envs,)``) and infos; copies that ended are
            reset, their last observations in ``infos["final_obs"]``
        """
        torch_actions = []
        for agent in self.agents:
            action = th.as_tensor(np.asarray(actions[agent]))
            if isinstance(self._act_spaces[agent], spaces.Discrete):
                action = action.reshape(self.num_envs, 1).long()
            torch_actions.append(action.reshape(self.num_envs, -1).float() if self.continuous_actions else action)
        obs_t, rew_t, terminated, truncated, _ = self._env.step(torch_actions)
        obs = self._numpy(obs_t)
        rewards = {
            a: r.detach().cpu().numpy().astype(np.float64).reshape(self.num_envs)
            for a, r in zip(self.agents, rew_t, strict=True)
        }
        term = terminated.cpu().numpy().astype(bool).reshape(self.num_envs)
        trunc = truncated.cpu().numpy().astype(bool).reshape(self.num_envs) & ~term
        ended = np.flatnonzero(term | trunc)
        infos: dict[str, Any] = {}
        if len(ended):
            # A row per copy (the batched-env contract): copy k's last observation in row k where it ended.
            infos["final_obs"] = {a: obs[a].copy() for a in self.agents}
            for k in ended:
                self._env.reset_at(int(k), return_observations=False)
            fresh = self._numpy(self._observations())
            for a in self.agents:
                obs[a][ended] = fresh[a][ended]
        return (
            obs,
            rewards,
            {a: term.copy() for a in self.agents},
            {a: trunc.copy() for a in self.agents},
            infos,
        )

    def make_parallel_env(self, **overrides: Any) -> VmasParallelEnv:
        """:return: a one-copy PettingZoo ``ParallelEnv`` of the same scenario, for evaluation"""
        kwargs = dict(
            scenario=self.scenario,
            max_steps=self.max_steps,
            continuous_actions=self.continuous_actions,
            **self.scenario_kwargs,
        )
        kwargs.update(overrides)
        return VmasParallelEnv(**kwargs)

    def close(self) -> None:
        pass


class VmasParallelEnv(ParallelEnv):
    """
    One copy of a VMAS scenario as a PettingZoo ``ParallelEnv`` (for evaluation, rendering and tests).

    :param scenario: as :class:`VmasEnv`
    :param max_steps: episode horizon
    :param continuous_actions: continuous or discrete actions
    :param render_mode: ``None`` or ``"rgb_array"`` (VMAS's renderer)
    :param scenario_kwargs: keywords of the scenario
    """

    metadata = {"name": "vmas_parallel", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        scenario: Any,
        max_steps: int | None = 100,
        continuous_actions: bool = True,
        render_mode: str | None = None,
        **scenario_kwargs: Any,
    ):
        self._batch = VmasEnv(scenario, 1, max_steps, continuous_actions, **scenario_kwargs)
        self.possible_agents = list(self._batch.possible_agents)
        self.agents: list[str] = []
        self.render_mode = render_mode

    def observation_space(self, agent: str) -> gymnasium.Space:
        return self._batch.observation_space(agent)

    def action_space(self, agent: str) -> gymnasium.Space:
        return self._batch.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, _ = self._batch.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return {a: o[0] for a, o in obs.items()}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        batched = {a: np.asarray(actions[a])[None] for a in self.agents}
        obs, rew, term, trunc, info = self._batch.step(batched)
        if "final_obs" in info:  # the copy ended (and was reset): report its last observation, as a ParallelEnv does
            obs = info["final_obs"]
        agents = self.agents
        ended = bool(term[agents[0]][0] or trunc[agents[0]][0])  # VMAS ends all agents of a copy together
        if ended:
            self.agents = []
        return (
            {a: obs[a][0] for a in agents},
            {a: float(rew[a][0]) for a in agents},
            {a: bool(term[a][0]) for a in agents},
            {a: bool(trunc[a][0]) for a in agents},
            {a: {} for a in agents},
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._batch._env.render(mode="rgb_array", env_index=0)

    def close(self) -> None:
        pass
