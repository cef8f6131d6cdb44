"""Small ParallelEnvs and shared helpers for fast tests of the team machinery."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import networkx as nx
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from sb3_deco import DecoTeam, QDeco
from sb3_deco_envs import spread


class TinyTeamEnv(ParallelEnv, EzPickle):
    """
    ``n_agents`` agents on a line, episodes of ``length`` steps that end by truncation or by termination.

    Agent i's private reward is ``−|x_i − target_i|`` plus a penalty when it picks action 0, so the
    rewards differ between agents; ``linear_reward`` makes it linear in the state and actions instead (a
    linear estimator can then fit the team reward exactly); ``heterogeneous`` gives agent_0 a third action;
    ``bad_reward`` injects NaN at step 2.
    """

    metadata = {"name": "tiny_team_v0", "render_modes": []}

    def __init__(
        self,
        n_agents: int = 3,
        length: int = 5,
        terminate: bool = False,
        continuous: bool = False,
        bad_reward: bool = False,
        linear_reward: bool = False,
        heterogeneous: bool = False,
        render_mode: str | None = None,
    ):
        EzPickle.__init__(
            self, n_agents, length, terminate, continuous, bad_reward, linear_reward, heterogeneous, render_mode
        )
        self.linear_reward, self.heterogeneous = linear_reward, heterogeneous
        self.n_agents, self.length, self.terminate = n_agents, length, terminate
        self.continuous, self.bad_reward, self.render_mode = continuous, bad_reward, render_mode
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self._rng = np.random.default_rng()

    @functools.cache  # noqa: B019
    def observation_space(self, agent: str) -> spaces.Space:
        return spaces.Box(-10.0, 10.0, (2,), np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        if self.continuous:
            return spaces.Box(-1.0, 1.0, (1,), np.float32)
        # heterogeneous: agent_0 has a third action (a faster move)
        return spaces.Discrete(3 if self.heterogeneous and agent == "agent_0" else 2)

    def _obs(self) -> dict:
        return {
            a: np.array([self.x[i], self.t / self.length], dtype=np.float32) for i, a in enumerate(self.possible_agents)
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.x = self._rng.uniform(-1, 1, self.n_agents)
        self.t = 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        moves = np.array([float(np.asarray(actions[a]).reshape(-1)[0]) for a in self.possible_agents])
        if not self.continuous:
            moves = 2 * moves - 1
        self.x = np.clip(self.x + 0.1 * moves, -10, 10)
        self.t += 1
        targets = np.linspace(-0.5, 0.5, self.n_agents)
        if self.linear_reward:
            # Linear in the next position and the own action, with a different slope per agent.
            rewards = {a: float((i - 1) * self.x[i] + 0.3 * i * moves[i]) for i, a in enumerate(self.agents)}
        else:
            rewards = {a: float(-abs(self.x[i] - targets[i]) - 0.1 * (moves[i] < 0)) for i, a in enumerate(self.agents)}
        if self.bad_reward and self.t == 2:
            rewards[self.agents[-1]] = float("nan")
        done = self.t >= self.length
        terms = {a: done and self.terminate for a in self.agents}
        truncs = {a: done and not self.terminate for a in self.agents}
        obs = self._obs()
        if done:
            self.agents = []
        return obs, rewards, terms, truncs, {a: {} for a in self.possible_agents}


@pytest.fixture
def tiny_env():
    return lambda **kw: lambda: TinyTeamEnv(**kw)


@pytest.fixture
def one_torch_thread():
    """Torch on one thread while a test builds teams: DecoTeam's ``torch_threads`` covers ``learn`` only, and the
    networks' orthogonal initialisation on several threads crawls on a busy 2-core machine."""
    import torch as th

    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)


#: Spread with three agents on private rewards, 25 steps an episode (the stacking tests' env).
SPREAD_3 = functools.partial(spread.parallel_env, N=3, max_cycles=25, reward_mode="private")


def make_team(
    algo: type = QDeco,
    env: Callable[..., ParallelEnv] = TinyTeamEnv,
    graph: nx.Graph | None = None,
    env_kwargs: dict[str, Any] | None = None,
    **kwargs: Any,
) -> DecoTeam:
    """
    A team for a test; a test module binds its own settings with ``functools.partial``.

    :param algo: the algorithm
    :param env: an env factory, called with ``env_kwargs`` (:class:`TinyTeamEnv`'s three agents by default)
    :param graph: the communication graph (a path over the env's agents by default)
    :param env_kwargs: the env's keywords
    :param kwargs: :class:`~sb3_deco.DecoTeam`'s keywords (``config=``, ``consensus=``) and the algorithm's
    :return: the team
    """
    factory = functools.partial(env, **(env_kwargs or {}))
    if graph is None:
        graph = nx.path_graph(len(factory().possible_agents))
    return DecoTeam(algo, factory, graph, **kwargs)
