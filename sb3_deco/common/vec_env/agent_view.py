"""The per-agent ``VecEnv`` views SB3 models see of a team's joint env.

Each agent's SB3 model is given an :class:`AgentVecEnv`: it supplies the agent's spaces and ``num_envs`` (so
callbacks, the logger and ``save``/``load`` work unchanged) but cannot be stepped on its own.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_deco.common.vec_env.batched import BatchedJointEnv
from sb3_deco.common.vec_env.joint import JointVecEnv
from sb3_deco.common.vec_env.subproc import SubprocJointVecEnv


class AgentVecEnv(VecEnv):
    """
    Agent ``i``'s view of the joint env: its spaces and ``num_envs``, for SB3's machinery.

    The view is stepped by :class:`~sb3_deco.common.team.team.DecoTeam`, never by the model: ``reset``
    returns the agent's slice of the current joint observation, and ``seed`` is left to the team.

    :param joint: the team's joint env (ParallelEnv copies or a batched env)
    :param agent_index: the agent's index in ``possible_agents``
    """

    def __init__(self, joint: JointVecEnv | BatchedJointEnv | SubprocJointVecEnv, agent_index: int):
        self.joint = joint
        self.agent_index = agent_index
        self.agent = joint.agents[agent_index]
        self.state_space = joint.state_space
        self.joint_action_spaces = list(joint.action_spaces)
        super().__init__(joint.num_envs, joint.observation_spaces[agent_index], joint.action_spaces[agent_index])

    def reset(self) -> np.ndarray:
        if self.joint.obs is None:
            self.joint.reset()
        assert self.joint.obs is not None
        return self.joint.obs[self.agent]

    def step_async(self, actions: np.ndarray) -> None:
        raise RuntimeError(f"{self.agent}'s view is stepped by its DecoTeam, not by the agent's model")

    def step_wait(self) -> Any:
        raise RuntimeError(f"{self.agent}'s view is stepped by its DecoTeam, not by the agent's model")

    def seed(self, seed: int | None = None) -> list[int | None]:
        # SB3 seeds each model's env; the team seeds the joint env once instead.
        return [None] * self.num_envs

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return self.joint.get_attr(attr_name, list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        self.joint.set_attr(attr_name, value, list(self._get_indices(indices)))

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return self.joint.env_method(method_name, method_args, method_kwargs, list(self._get_indices(indices)))

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
