"""Rollout buffer of a Deco agent: SB3's ``RolloutBuffer`` plus what the team-level steps need.

Besides the agent's own ``o^i, a^i, r^i`` it stores the global state ``s`` and the joint action
``a`` (inputs of the consensus-averaged ``R(s, a; λ)`` and of the critic), the team reward ``r̄``
(for logging, and as the training signal of the Central baselines only), and, for steps that ended
an episode by time limit, the terminal state and observation, so that the critic can be
bootstrapped there once the estimated rewards ``r̂`` are known (after consensus).
"""

from __future__ import annotations

import mmap
from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer

#: The fields that ``get()`` flattens in place (env-major), as SB3's ``RolloutBuffer`` does.
TRAINING_FIELDS = ("observations", "actions", "values", "log_probs", "advantages", "returns")


class DecoRolloutBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    states: th.Tensor
    joint_actions: th.Tensor
    #: The own action as the critic reads it, where the algorithm stored one for the rollout (else None).
    critic_actions: th.Tensor | None = None


class DecoRolloutBuffer(RolloutBuffer):
    """
    :param buffer_size: steps per environment in a rollout (``n_steps``)
    :param observation_space: the agent's observation space
    :param action_space: the agent's action space
    :param device: torch device
    :param gae_lambda: GAE / TD(λ) factor
    :param gamma: discount factor (1 for the average-reward objective)
    :param n_envs: number of environment copies
    :param state_dim: size of the (preprocessed, flat) global state vector
    :param joint_action_dim: size of the joint action vector (one-hot or continuous, concatenated)
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1.0,
        gamma: float = 0.99,
        n_envs: int = 1,
        state_dim: int = 1,
        joint_action_dim: int = 1,
    ):
        self.state_dim = int(state_dim)
        self.joint_action_dim = int(joint_action_dim)
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        shape = (self.buffer_size, self.n_envs)
        self.states = np.zeros((*shape, self.state_dim), dtype=np.float32)
        self.joint_actions = np.zeros((*shape, self.joint_action_dim), dtype=np.float32)
        self.private_rewards = np.zeros(shape, dtype=np.float32)
        self.team_rewards = np.zeros(shape, dtype=np.float32)
        self.truncated = np.zeros(shape, dtype=bool)
        # The terminal fields are written only where an episode is truncated: their pages become resident there only.
        self.terminal_states = lazy_zeros((*shape, self.state_dim), np.float32)
        self.terminal_obs = lazy_zeros((*shape, *self.obs_shape), self.observation_space.dtype)
        # Joint-action critics only: the joint action sampled at the terminal observation, for the bootstrap.
        self.terminal_joint_actions = lazy_zeros((*shape, self.joint_action_dim), np.float32)
        # Set by the team at the end of a rollout: what follows the last stored step.
        self.last_obs: np.ndarray | None = None
        self.last_states: np.ndarray | None = None
        self.last_dones: np.ndarray | None = None
        self.last_joint_actions: np.ndarray | None = None
        # ``(n_steps, n_envs, k)``: the action as the critic reads it, set at the rollout's end: the compatible
        # critic's standardised noise under the policy that acted (a joint one's: every agent's, set by the team).
        self.critic_actions: np.ndarray | None = None
        super().reset()

    def release(self) -> None:
        """Empty every array (what a closed team drops); ``reset()`` allocates them again."""
        for name, value in list(vars(self).items()):
            if isinstance(value, np.ndarray):
                setattr(self, name, np.empty((0, *value.shape[1:]), dtype=value.dtype))
        self.pos, self.full, self.generator_ready = 0, False, False

    def add_transition(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        private_reward: np.ndarray,
        team_reward: np.ndarray,
        episode_start: np.ndarray,
        log_prob: th.Tensor,
        state: np.ndarray,
        joint_action: np.ndarray,
        truncated: np.ndarray,
        terminal_state: np.ndarray | None = None,
        terminal_obs: np.ndarray | None = None,
        terminal_joint_action: np.ndarray | None = None,
    ) -> None:
        """
        Store one vector step. Values and training rewards are filled in after consensus, by the algorithm.

        :param obs: ``(n_envs, *obs_shape)`` the agent's observations ``o^i_t``
        :param action: ``(n_envs, ...)`` its actions ``a^i_t``
        :param private_reward: ``(n_envs,)`` its own rewards ``r^i_t``
        :param team_reward: ``(n_envs,)`` the team reward ``r̄_t`` (logging and Central only)
        :param episode_start: ``(n_envs,)`` whether ``o_t`` starts an episode
        :param log_prob: ``(n_envs,)`` ``log π(a^i_t | o^i_t)``
        :param state: ``(n_envs, state_dim)`` global states ``s_t``
        :param joint_action: ``(n_envs, joint_action_dim)`` joint actions ``a_t``
        :param truncated: ``(n_envs,)`` the episode ended by time limit at this step (bootstrap)
        :param terminal_state: ``(n_envs, state_dim)`` ``s_{t+1}`` where truncated
        :param terminal_obs: ``(n_envs, *obs_shape)`` ``o^i_{t+1}`` where truncated
        :param terminal_joint_action: ``(n_envs, joint_action_dim)`` a joint action sampled at ``o_{t+1}`` where
            truncated (joint-action critics bootstrap on it)
        """
        pos = self.pos
        self.states[pos] = state
        self.joint_actions[pos] = joint_action
        self.private_rewards[pos] = private_reward
        self.team_rewards[pos] = team_reward
        self.truncated[pos] = truncated
        # Only the truncated rows are ever read (the bootstrap); the others stay untouched, so that the terminal
        # fields cost memory only where an episode was truncated (lazy_zeros).
        rows = np.asarray(truncated, dtype=bool).reshape(self.n_envs)
        if terminal_state is not None and rows.any():
            self.terminal_states[pos][rows] = np.asarray(terminal_state).reshape(self.n_envs, self.state_dim)[rows]
        if terminal_obs is not None and rows.any():
            self.terminal_obs[pos][rows] = np.asarray(terminal_obs).reshape((self.n_envs, *self.obs_shape))[rows]
        if terminal_joint_action is not None:
            self.terminal_joint_actions[pos] = terminal_joint_action
        zeros = th.zeros(self.n_envs)
        super().add(obs, action, private_reward, episode_start, zeros, log_prob)

    def flat(self, name: str) -> np.ndarray:
        """
        :param name: a ``(n_steps, n_envs, ...)`` field
        :return: it reshaped to ``(n_steps * n_envs, ...)`` in step-major order (not a copy where possible)
        """
        if self.generator_ready and name in TRAINING_FIELDS:
            raise RuntimeError(f"{name!r} was flattened for training by get(); read it before train()")
        arr = self.__dict__[name]
        return arr.reshape(self.buffer_size * self.n_envs, *arr.shape[2:])

    def get(self, batch_size: int | None = None) -> Generator[DecoRolloutBufferSamples, None, None]:  # type: ignore[override]
        assert self.full, "the rollout buffer is not full"
        n = self.buffer_size * self.n_envs
        indices = self.permutation()
        self.prepare_training()
        batch_size = n if batch_size is None else batch_size
        for start in range(0, n, batch_size):
            yield self._get_samples(indices[start : start + batch_size])

    def permutation(self) -> np.ndarray:
        """:return: one epoch's sample order, drawn as SB3 draws it: from the global numpy stream (the team runs
        the agents in a fixed order, or each on its own streams)"""
        return np.random.permutation(self.buffer_size * self.n_envs)  # noqa: NPY002

    def prepare_training(self) -> None:
        """Flatten the training fields in place (env-major), once per rollout, as SB3's ``get()`` does."""
        if self.generator_ready:
            return
        for name in TRAINING_FIELDS:
            self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
        self._flat_states = self.swap_and_flatten(self.states)
        self._flat_joint_actions = self.swap_and_flatten(self.joint_actions)
        self._flat_critic_actions = None if self.critic_actions is None else self.swap_and_flatten(self.critic_actions)
        self.generator_ready = True

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> DecoRolloutBufferSamples:  # type: ignore[override]
        data = (
            self.observations[batch_inds],
            self.actions[batch_inds].astype(np.float32, copy=False),
            self.values[batch_inds].flatten(),
            self.log_probs[batch_inds].flatten(),
            self.advantages[batch_inds].flatten(),
            self.returns[batch_inds].flatten(),
            self._flat_states[batch_inds],
            self._flat_joint_actions[batch_inds],
        )
        critic = self._flat_critic_actions
        samples = DecoRolloutBufferSamples(*tuple(map(self.to_torch, data)))
        return samples if critic is None else samples._replace(critic_actions=self.to_torch(critic[batch_inds]))


def lazy_zeros(shape: tuple[int, ...], dtype: np.dtype | type | None) -> np.ndarray:
    """
    :param shape: the array's shape
    :param dtype: its dtype
    :return: zeros in an anonymous memory map of their own, whose pages become resident only where written and go
        back to the system when the array is freed (``np.zeros`` may take them from reused heap memory, which the
        C library clears, so resident, once an array of that size was freed)
    """
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    if nbytes < mmap.PAGESIZE:
        return np.zeros(shape, dtype=dtype)
    return np.frombuffer(mmap.mmap(-1, nbytes), dtype=dtype).reshape(shape)
