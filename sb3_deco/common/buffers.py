"""Rollout buffer of a Deco agent: SB3's ``RolloutBuffer`` plus what the team-level steps need.

Besides the agent's own ``o^i, a^i, r^i`` it stores the global state ``s`` and the joint action
``a`` (inputs of the consensus-averaged ``R(s, a; λ)`` and of the critic), the team reward ``r̄``
(for logging, and as the training signal of the Central baselines only), and, for steps that ended
an episode by time limit, the terminal state and observation, so that the critic can be
bootstrapped there once the estimated rewards ``r̂`` are known (after consensus).
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer

from sb3_deco.common.policies import mlp_parameter_count, policy_parameter_count
from sb3_deco.common.utils import flat_dim

#: A gibibyte, the unit of the team's memory bound (``DecoTeam(memory_limit=...)``).
GIB = 1024**3
#: Bytes held per parameter: its value, its gradient and Adam's two moments.
BYTES_PER_PARAMETER = 16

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
        self.terminal_states = np.zeros((*shape, self.state_dim), dtype=np.float32)
        self.terminal_obs = np.zeros((*shape, *self.obs_shape), dtype=self.observation_space.dtype)
        # Joint-action critics only: the joint action sampled at the terminal observation, for the bootstrap.
        self.terminal_joint_actions = np.zeros((*shape, self.joint_action_dim), dtype=np.float32)
        # Set by the team at the end of a rollout: what follows the last stored step.
        self.last_obs: np.ndarray | None = None
        self.last_states: np.ndarray | None = None
        self.last_dones: np.ndarray | None = None
        self.last_joint_actions: np.ndarray | None = None
        # ``(n_steps, n_envs, k)``: the action as the critic reads it, set at the rollout's end: the compatible
        # critic's standardised noise under the policy that acted (a joint one's: every agent's, set by the team).
        self.critic_actions: np.ndarray | None = None
        super().reset()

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
        if terminal_state is not None:
            self.terminal_states[pos] = terminal_state
        if terminal_obs is not None and np.any(truncated):
            # Only the truncated rows are ever read (the bootstrap); the others stay untouched, so that large image
            # observations cost memory only where an episode was truncated.
            rows = np.asarray(truncated, dtype=bool).reshape(self.n_envs)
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


@dataclass
class MemoryEstimate:
    """What an agent's learner holds, in bytes (the team's memory check, :func:`check_memory`)."""

    #: parameters of the policy and the reward estimators, with their gradients and optimiser moments
    networks: int = 0
    #: the rollout buffer, with the copies its training makes
    rollout: int = 0
    #: the reward replay (``estimator_buffer_size`` rows at most)
    replay: int = 0

    @property
    def total(self) -> int:
        return self.networks + self.rollout + self.replay


def rollout_buffer_bytes(
    n_steps: int,
    n_envs: int,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    state_dim: int,
    joint_action_dim: int,
) -> int:
    """
    :return: the bytes of a :class:`DecoRolloutBuffer`: the observations (in their dtype), the terminal observations
        and the flattened copy training makes of them; states and joint actions, each with its terminal and
        flattened copies and the estimator's input; the scalar fields
    """
    rows = int(n_steps) * int(n_envs)
    obs = int(np.prod(observation_space.shape or (1,))) * np.dtype(observation_space.dtype or np.float32).itemsize
    actions = int(np.prod(action_space.shape or (1,))) * 8
    return rows * (3 * obs + 4 * 4 * (int(state_dim) + int(joint_action_dim)) + actions + 12 * 4)


def replay_bytes(rows: int, input_dim: int) -> int:
    """:return: the bytes of a reward replay of ``rows`` float32 ``(input, target)`` samples"""
    return int(rows) * 4 * (int(input_dim) + 1)


def replay_rows(model: Any, samples: int = 0) -> int:
    """:return: the rows of a learner's reward replay once ``samples`` more are written (0 without a replay)"""
    if not model.uses_reward_estimator or model.estimator_buffer_size <= 0:
        return 0
    replay = getattr(model, "_reward_replay", None)
    size = 0 if replay is None else int(replay["size"])
    return min(model.estimator_buffer_size, size + int(samples))


def learner_memory(model: Any, rows: int = 0) -> MemoryEstimate:
    """
    The bytes a learner holds, also before its networks and buffers are built (``_init_setup_model=False``).

    :param model: a :class:`~sb3_deco.common.base_algorithm.DecoOnPolicyAlgorithm`
    :param rows: rows of the reward replay to count
    :return: networks (with gradients and optimiser moments), rollout buffer and replay
    """
    if getattr(model, "_estimator_action_dim", None) is None:
        model._setup_estimator_actions()
    estimator_input = model.state_dim + model._estimator_action_dim
    policy = getattr(model, "policy", None)
    if policy is not None:
        modules = [policy, getattr(model, "reward_estimator", None), getattr(model, "truncated_estimator", None)]
        params = sum(p.numel() for m in modules if m is not None for p in m.parameters())
    else:
        arch = list(model.estimator_kwargs.get("net_arch", (64, 64)))
        params = policy_parameter_count(
            model.policy_class,
            model.observation_space,
            model.action_space,
            model._critic_input_dim(),
            model._critic_output_dim(),
            model.policy_kwargs,
        )
        if model.uses_reward_estimator:
            params += mlp_parameter_count([estimator_input, *arch, 1])
        if getattr(model, "uses_truncated_estimator", False):
            params += mlp_parameter_count([model.state_dim + flat_dim(model.action_space), *arch, 1])
    rollout = rollout_buffer_bytes(
        model.n_steps,
        model.n_envs,
        model.observation_space,
        model.action_space,
        model.state_dim,
        model.joint_action_dim,
    )
    return MemoryEstimate(BYTES_PER_PARAMETER * params, rollout, replay_bytes(rows, estimator_input))


def check_team_memory(models: Sequence[Any], samples: int, limit_gib: float | None, state_of: str | None) -> None:
    """
    Refuse learners that would hold more than ``limit_gib``, before they allocate it.

    :param models: the learners, built or not
    :param samples: samples each will write into its reward replay
    :param limit_gib: the bound in GiB (``DecoTeam(memory_limit=...)``); None checks nothing
    :param state_of: the env's name where the global state is its own ``state()``, else None
    :raises MemoryError: naming the parts, the settings behind them and ``memory_limit``
    """
    if limit_gib is None:
        return
    estimates = [learner_memory(m, replay_rows(m, samples)) for m in models]
    first = models[0]
    params = max(e.networks for e in estimates) // BYTES_PER_PARAMETER
    replay = (
        f"estimator_buffer_size={first.estimator_buffer_size} samples of {first.state_dim} state floats plus the "
        "joint action"
    )
    if state_of is not None:
        replay += (
            f"; the state is {state_of}'s state(): set state_is_concat_obs = True on the env (env.unwrapped) to use "
            "the observations"
        )
    knobs = {
        "replay": replay,
        "networks": f"{params / 1e6:.1f}M parameters in the largest learner; a CNN's features_dim sets most of them: "
        "policy_kwargs={'features_extractor_kwargs': {'features_dim': 64}}",
        "rollout": f"n_steps={first.n_steps} x {first.n_envs} env copies of observations and states",
    }
    check_memory(estimates, limit_gib, knobs)


def check_memory(estimates: Sequence[MemoryEstimate], limit_gib: float | None, knobs: dict[str, str]) -> None:
    """
    Refuse a team whose learners would hold more than ``limit_gib``, before it allocates it.

    :param estimates: one per learner
    :param limit_gib: the bound in GiB; None checks nothing
    :param knobs: the settings behind each part (``"replay"``, ``"networks"``, ``"rollout"``), said in the message
    :raises MemoryError: naming the parts, their settings and ``memory_limit``
    """
    if limit_gib is None:
        return
    total = sum(e.total for e in estimates)
    if total <= limit_gib * GIB:
        return
    parts = {
        "replay": sum(e.replay for e in estimates),
        "networks": sum(e.networks for e in estimates),
        "rollout": sum(e.rollout for e in estimates),
    }
    said = "; ".join(
        f"{name} {size / GIB:.2f} GiB ({knobs[name]})"
        for name, size in sorted(parts.items(), key=lambda item: -item[1])
        if size
    )
    raise MemoryError(
        f"the team's {len(estimates)} learners would hold about {total / GIB:.2f} GiB, above memory_limit="
        f"{limit_gib:g} GiB: {said}. Lower those settings, or raise memory_limit (DecoTeam(memory_limit=...); None "
        "checks nothing)"
    )
