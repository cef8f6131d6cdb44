"""The joint vector of ParallelEnv copies, and the encodings of observations and states it applies.

SuperSuit's vector wrappers lose PettingZoo's truncation flag (PettingZoo #1126) and cannot be
seeded, so the team steps ``n_envs`` plain ``ParallelEnv`` copies itself. Each agent's SB3 model
is given a view of it (:class:`~sb3_deco.common.vec_env.agent_view.AgentVecEnv`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first

from sb3_deco.common.utils import executed_box_action, flat_dim, flatten_batch, joint_action_vector


@dataclass
class JointStep:
    """What one vector step of the joint env returns; arrays are ``(n_envs, ...)`` unless noted."""

    #: agent -> next observations (after auto-reset where an episode ended)
    obs: dict[str, np.ndarray]
    #: flat global states of ``obs``
    states: np.ndarray
    #: ``(n_envs, n_agents)`` private rewards, in agent order
    rewards: np.ndarray
    #: the team reward ``r̄ = mean_i r^i``, the mean of the private rewards in every reward mode (paper Sec. 2)
    team_rewards: np.ndarray
    #: the env's own score of the step: its ``info["team_reward"]`` where it reports one, else ``r̄``
    scores: np.ndarray
    #: the joint action that was executed (flat, one-hot for Discrete)
    joint_actions: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    #: per env, agent -> info dict
    infos: list[dict[str, dict[str, Any]]]
    #: agent -> final observations of the episodes that ended (rows of other envs are zeros)
    terminal_obs: dict[str, np.ndarray]
    #: flat global states of ``terminal_obs`` where the episode was truncated (the critics bootstrap there); zeros
    #: for episodes that terminated, whose final state nothing reads (an env's ``state()`` may fail there)
    terminal_states: np.ndarray

    @property
    def dones(self) -> np.ndarray:
        return self.terminated | self.truncated


def check_parallel_env(env: Any) -> None:
    """
    :raises ValueError: for a PettingZoo AEC env (agents acting one at a time), which the team cannot step, and for
        a batched env that a factory made (the team would step ``n_envs`` copies of all its copies)
    """
    # The batched interface's marker (sb3_deco.common.vec_env.batched.is_batched_env; that module imports this one).
    if getattr(env, "is_batched", False):
        raise ValueError(
            f"the env factory made a batched env ({type(env).__name__} with num_envs={getattr(env, 'num_envs', '?')}); "
            "pass the batched env itself, DecoTeam(algo, env_instance, graph), not a factory of it"
        )
    if isinstance(env, AECEnv):
        raise ValueError(
            f"{type(env).__name__} is a PettingZoo AEC env (agents act in turn); DecoTeam steps all agents at once "
            "and needs a ParallelEnv. Convert it with pettingzoo.utils.aec_to_parallel(env), which is valid when "
            "every agent acts once per cycle and rewards are given at the cycle's end (as in MPE), or use the "
            "env's own parallel_env()"
        )


STRUCTURED_SPACES = (spaces.Dict, spaces.Tuple)


def is_channel_last_image(space: spaces.Space) -> bool:
    """:return: whether ``space`` is a uint8 image with its 1, 3 or 4 channels last (SB3 transposes those)"""
    return (
        is_image_space(space, check_channels=True) and not is_image_space_channels_first(space)  # type: ignore[arg-type]
    )


def encoded_observation_space(agent: str, space: spaces.Space) -> spaces.Space:
    """
    The observation space the agent's model sees: Dict and Tuple observations are flattened
    (``gymnasium.spaces.flatten``: Box parts as they are, discrete parts one-hot) into a float32 Box, which the MLP
    actor, the global state of the critics and the reward estimator read; channel-last uint8 images are transposed
    to channel-first, as SB3's ``VecTransposeImage`` does for its CNNs; other spaces are kept.

    :param agent: the agent's name (for the error message)
    :param space: its observation space in the env
    :return: the encoded space
    :raises ValueError: naming the agent, for spaces the team cannot encode
    """
    if is_channel_last_image(space):
        assert isinstance(space, spaces.Box)
        return spaces.Box(0, 255, (space.shape[2], space.shape[0], space.shape[1]), np.uint8)
    try:
        if isinstance(space, STRUCTURED_SPACES):
            flat = spaces.flatten_space(space)
            assert isinstance(flat, spaces.Box)
            return spaces.Box(flat.low.astype(np.float32), flat.high.astype(np.float32), flat.shape, np.float32)
        flat_dim(space)
    except (ValueError, NotImplementedError, AssertionError, TypeError):
        raise ValueError(
            f"{agent}'s observation space {space} is not supported: the actor, the global state (critics) and "
            "the reward estimator need Box, Discrete, MultiDiscrete or MultiBinary observations, or Dict / Tuple "
            "spaces of those. Flatten it first, e.g. with supersuit.flatten_v0(env)"
        ) from None
    return space


def encode_observation(space: spaces.Space, obs: Any) -> np.ndarray:
    """
    :return: an observation of the env's ``space`` as the agent's model sees it: flattened if structured,
        channel-first if a channel-last image (also for a batch of images, ``(n, H, W, C)``)
    """
    if isinstance(space, STRUCTURED_SPACES):
        return np.asarray(spaces.flatten(space, obs), dtype=np.float32)
    if is_channel_last_image(space):
        return np.moveaxis(np.asarray(obs), -1, -3)
    return np.asarray(obs)


#: Image observations enter the global state average-pooled to at most this many pixels per side (per channel).
IMAGE_STATE_SIDE = 8


def _pooled_side(size: int) -> int:
    return min(size, IMAGE_STATE_SIDE)


def state_part_dim(space: spaces.Space) -> int:
    """:return: the size of an agent's part of the global state (see :func:`flat_state_part`)"""
    if is_image_space(space):
        channels, height, width = tuple(space.shape or ())  # encoded images are channel-first
        return int(channels * _pooled_side(height) * _pooled_side(width))
    return flat_dim(space)


def flat_state_part(space: spaces.Space, obs: np.ndarray) -> np.ndarray:
    """
    An agent's part of the global state that the critics and estimators read when the env has no ``state()``.

    Images are average-pooled to at most ``IMAGE_STATE_SIDE`` pixels per side and scaled to ``[0, 1]`` (a 36×36×3
    view gives 192 floats instead of 3,888), a fixed encoding that every agent computes alike, so critics and
    estimators that consensus mixes read the same input; for more detail, give the env a compact ``state()``.

    :param space: an agent's (encoded) observation space
    :param obs: ``(n, *shape)`` its observations
    :return: their part of the global state, flat floats
    """
    if is_image_space(space):
        channels, height, width = tuple(space.shape or ())
        pooled = th.nn.functional.adaptive_avg_pool2d(
            th.as_tensor(np.asarray(obs), dtype=th.float32), (_pooled_side(height), _pooled_side(width))
        )
        return (pooled.reshape(len(obs), -1) / 255.0).numpy()
    return flatten_batch(space, obs)


def encoded_state_space(space: spaces.Space) -> spaces.Space:
    """
    :param space: an env's ``state_space``
    :return: the space of its global state as the critics and estimators read it: a flat float32 Box, with an
        image state (a uint8 image, channels first or last) average-pooled as image observations are
        (:func:`flat_state_part`)
    """
    image = _state_image_space(space)
    dim = state_part_dim(image) if image is not None else flat_dim(space)
    return spaces.Box(-np.inf, np.inf, (dim,), np.float32)


def _state_image_space(space: spaces.Space) -> spaces.Space | None:
    """:return: the channel-first image space of an image ``state_space``, or None for other spaces"""
    if is_channel_last_image(space):
        return encoded_observation_space("state", space)
    if is_image_space(space, check_channels=True):
        return space
    return None


def encode_states(space: spaces.Space, states: np.ndarray) -> np.ndarray:
    """
    :param space: an env's ``state_space``
    :param states: ``(n, *shape)`` what its ``state()`` returned for ``n`` copies
    :return: ``(n, dim)`` flat float32 global states (:func:`encoded_state_space`): a 560×880×3 image state
        becomes 192 floats instead of 1.5 million, which every critic and estimator row would otherwise hold
    """
    image = _state_image_space(space)
    if image is None:
        return flatten_batch(space, states)
    return flat_state_part(image, encode_observation(space, states) if image is not space else states)


def raise_early_exit(ended: Sequence[str], agents: Sequence[str], copy: int) -> None:
    """:raises ValueError: for agents that ended their episode before the others (not supported yet)"""
    going_on = [a for a in agents if a not in ended]
    raise ValueError(
        f"agent(s) {list(ended)} ended the episode in env copy {copy} while {going_on} go on: every agent must end "
        "an episode at the same step (agents that leave early are not supported yet). Keep a finished agent in the "
        "env until the episode ends, e.g. with a fixed observation, its actions ignored and a zero reward"
    )


class CopyAccess:
    """Attribute and method access to the env copies held in ``self.envs`` (what SB3's ``VecEnv`` calls reach)."""

    envs: list[Any]

    def get_attr(self, name: str, indices: Sequence[int]) -> list[Any]:
        """:return: attribute ``name`` of the copies ``indices``"""
        return [getattr(self.envs[k], name) for k in indices]

    def set_attr(self, name: str, value: Any, indices: Sequence[int]) -> None:
        for k in indices:
            setattr(self.envs[k], name, value)

    def env_method(self, name: str, args: tuple, kwargs: dict, indices: Sequence[int]) -> list[Any]:
        """:return: what method ``name`` of each copy in ``indices`` returns"""
        return [getattr(self.envs[k], name)(*args, **kwargs) for k in indices]


class JointVecEnv(CopyAccess):
    """
    ``n_envs`` copies of a PettingZoo ``ParallelEnv``, stepped together with auto-reset.

    The global state is ``env.state()`` where the env has one, except when it declares
    ``state_is_concat_obs`` (as mpe2 and :mod:`sb3_deco_envs.spread` do), or has no ``state_space``: then it is
    built from the observations already at hand, concatenated in agent order. An image ``state()`` is
    average-pooled as image observations are (:func:`encode_states`).

    At the end of an episode ``state()`` is read only where the episode was truncated, the one place the critics
    bootstrap from it: some envs' ``state()`` fails once the episode has terminated (PettingZoo's multiwalker after
    a walker falls). Where it fails even there, the step bootstraps from the copy's last valid state and one warning
    names the env and ``state_is_concat_obs``.

    :param env_fns: one zero-argument factory per copy
    """

    def __init__(self, env_fns: Sequence[Callable[[], ParallelEnv]]):
        self.envs = [fn() for fn in env_fns]
        check_parallel_env(self.envs[0])
        self.num_envs = len(self.envs)
        first = self.envs[0]
        #: the env's name for messages: its metadata's (PettingZoo's ``multiwalker_v10``), else its class's
        self.env_name = str(getattr(first, "metadata", {}).get("name") or type(first).__name__)
        self.agents: list[str] = list(first.possible_agents)
        for env in self.envs[1:]:
            if list(env.possible_agents) != self.agents:
                raise ValueError("all env copies must have the same possible_agents")
        #: the env's observation spaces, and what the agents' models see (Dict / Tuple flattened)
        self.raw_observation_spaces = [first.observation_space(a) for a in self.agents]
        self.observation_spaces = [
            encoded_observation_space(a, sp) for a, sp in zip(self.agents, self.raw_observation_spaces, strict=True)
        ]
        self.action_spaces = [first.action_space(a) for a in self.agents]
        uses_env_state = (
            callable(getattr(first, "state", None))
            and getattr(first, "state_space", None) is not None
            and not getattr(first, "state_is_concat_obs", False)
            and not getattr(getattr(first, "unwrapped", first), "state_is_concat_obs", False)
        )
        self.uses_env_state = bool(uses_env_state)
        if self.uses_env_state:
            self.raw_state_space: spaces.Space = first.state_space
            self.state_space: spaces.Space = encoded_state_space(first.state_space)
        else:
            dim = sum(state_part_dim(sp) for sp in self.observation_spaces)
            self.raw_state_space = self.state_space = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self._seeds: list[int | None] = [None] * self.num_envs
        #: the agents (indices) whose mean reward is the team reward ``r̄``: all, unless some act with fixed policies
        self.team_indices: list[int] = list(range(len(self.agents)))
        self.obs: dict[str, np.ndarray] | None = None
        self.states: np.ndarray | None = None
        self._warned_state = False

    @property
    def state_dim(self) -> int:
        return flat_dim(self.state_space)

    def seed(self, seed: int | None) -> None:
        """
        :param seed: copy ``k`` is reset with ``seed + k`` at the next :meth:`reset`
        """
        self._seeds = [None if seed is None else seed + k for k in range(self.num_envs)]

    def _final_state(self, k: int) -> np.ndarray:
        """:return: copy ``k``'s flat state at the end of a truncated episode (see the class doc for failures)"""
        env = self.envs[k]
        try:
            return encode_states(self.raw_state_space, np.asarray(env.state())[None])[0]
        except Exception as exc:  # any failure of the env's own state(), reported once
            if not self._warned_state:
                self._warned_state = True
                name = self.env_name
                warnings.warn(
                    f"{name}'s state() failed after its episode ended ({type(exc).__name__}: {exc}); such steps "
                    "bootstrap from the copy's last valid state. To build the global state from the agents' "
                    "observations instead, set state_is_concat_obs = True on the env (e.g. "
                    "env.unwrapped.state_is_concat_obs = True in its factory)",
                    RuntimeWarning,
                    stacklevel=3,
                )
            assert self.states is not None
            return self.states[k]

    def _stack_obs(self, per_env: list[dict[str, Any]]) -> dict[str, np.ndarray]:
        pairs = zip(self.agents, self.raw_observation_spaces, strict=True)
        return {a: np.stack([encode_observation(sp, o[a]) for o in per_env]) for a, sp in pairs}

    def _state_rows(self, obs: dict[str, np.ndarray], envs: Sequence[int] | None = None) -> np.ndarray:
        if self.uses_env_state:
            ids = range(self.num_envs) if envs is None else envs
            raw = np.stack([np.asarray(self.envs[k].state()) for k in ids])
            return encode_states(self.raw_state_space, raw)
        return np.concatenate(
            [flat_state_part(sp, obs[a]) for a, sp in zip(self.agents, self.observation_spaces, strict=True)], axis=1
        )

    def reset(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """:return: agent -> ``(n_envs, *obs_shape)`` observations, and the flat global states"""
        per_env = []
        for env, seed in zip(self.envs, self._seeds, strict=True):
            obs, _ = env.reset(seed=seed)
            per_env.append(obs)
        self._seeds = [None] * self.num_envs
        self.obs = self._stack_obs(per_env)
        self.states = self._state_rows(self.obs)
        return self.obs, self.states

    def executed_action(self, index: int, action: np.ndarray) -> np.ndarray:
        """
        :param index: agent index
        :param action: ``(n_envs, ...)`` the policy's actions
        :return: the actions as executed (Box actions clipped to the bounds)
        """
        return executed_box_action(self.action_spaces[index], action)

    def step(self, actions: Sequence[np.ndarray]) -> JointStep:
        """
        :param actions: per agent (in agent order), ``(n_envs, ...)`` executed actions
        :return: the joint step; ended episodes are reset, and their final observations kept aside
        """
        assert self.obs is not None, "reset() must be called before step()"
        n, n_agents = self.num_envs, len(self.agents)
        joint = joint_action_vector(self.action_spaces, actions)
        rewards = np.zeros((n, n_agents), dtype=np.float64)
        team = np.zeros(n, dtype=np.float64)
        scores = np.zeros(n, dtype=np.float64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        infos: list[dict[str, dict[str, Any]]] = []
        next_obs: list[dict[str, Any]] = []
        ended: list[int] = []
        final_obs: dict[int, dict[str, Any]] = {}
        final_states: dict[int, np.ndarray] = {}
        # Per agent, the copies' actions as the env takes them (Python ints for Discrete), converted once.
        per_agent = [self._env_actions(actions[i], i) for i in range(n_agents)]
        for k, env in enumerate(self.envs):
            obs, rew, term, trunc, info = env.step({a: per_agent[i][k] for i, a in enumerate(self.agents)})
            rewards[k] = [rew[a] for a in self.agents]
            if not np.isfinite(rewards[k]).all():
                bad = [a for i, a in enumerate(self.agents) if not np.isfinite(rewards[k, i])]
                raise ValueError(f"non-finite reward from agent(s) {bad} in env copy {k}: {rewards[k].tolist()}")
            first_info = info.get(self.agents[0], {}) if info else {}
            team[k] = float(rewards[k, self.team_indices].mean())
            scores[k] = float(first_info["team_reward"]) if "team_reward" in first_info else team[k]
            done_flags = [bool(term[a]) or bool(trunc[a]) for a in self.agents]
            if any(done_flags) and not all(done_flags):
                raise_early_exit([a for a, d in zip(self.agents, done_flags, strict=True) if d], self.agents, k)
            terminated[k] = any(bool(term[a]) for a in self.agents)
            truncated[k] = all(done_flags) and not terminated[k]
            infos.append({a: dict(info.get(a, {})) for a in self.agents})
            if all(done_flags):
                ended.append(k)
                final_obs[k] = obs
                if self.uses_env_state and not terminated[k]:
                    final_states[k] = self._final_state(k)
                obs, _ = env.reset()
            next_obs.append(obs)
        self.obs = self._stack_obs(next_obs)
        self.states = self._state_rows(self.obs)
        terminal_obs = {a: np.zeros_like(self.obs[a]) for a in self.agents}
        terminal_states = np.zeros_like(self.states)
        if ended:
            for k in ended:
                for a in self.agents:
                    terminal_obs[a][k] = encode_observation(
                        self.raw_observation_spaces[self.agents.index(a)], final_obs[k][a]
                    )
            if self.uses_env_state:
                for k, state in final_states.items():
                    terminal_states[k] = state
            else:
                terminal_states[ended] = self._state_rows({a: terminal_obs[a][ended] for a in self.agents})
        return JointStep(
            self.obs,
            self.states,
            rewards,
            team,
            scores,
            joint,
            terminated,
            truncated,
            infos,
            terminal_obs,
            terminal_states,
        )

    def _env_actions(self, actions: np.ndarray, index: int) -> list[Any]:
        """:return: agent ``index``'s action for each copy: Python ints for Discrete, arrays of its dtype else"""
        if isinstance(self.action_spaces[index], spaces.Discrete):
            return np.asarray(actions).reshape(-1).astype(np.int64).tolist()
        return list(np.asarray(actions, dtype=self.action_spaces[index].dtype))

    def close(self) -> None:
        for env in self.envs:
            env.close()
