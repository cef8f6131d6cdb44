"""The team's joint env over a *batched* env: one object that steps all its copies at once with arrays.

A batched env (such as :class:`sb3_deco_envs.spread_vec.VectorSpread`) declares ``is_batched = True`` and has
``num_envs``, ``possible_agents``, ``observation_space(agent)`` / ``action_space(agent)``, and

- ``reset(seed=None) -> (obs, infos)``: ``obs`` agent -> ``(num_envs, *obs_shape)``; copy ``k`` seeded with
  ``seed + k``;
- ``step(actions) -> (obs, rewards, terminations, truncations, infos)``: every value agent -> ``(num_envs,
  ...)`` arrays, copies that ended already reset; ``infos`` holds per-copy arrays (e.g. ``"team_reward"``)
  and, whenever a copy ended, ``"final_obs"``.

**Final observations.** ``infos["final_obs"]`` is agent -> a ``(num_envs, *obs_shape)`` array with a row for
*every* copy: the rows of the copies that ended at this step (those whose every agent is terminated or truncated)
hold their last observations, before the reset; the other rows are not read (zeros, or anything). A batched env
may end its copies at different steps (a VMAS package falls in one copy while the others go on): row ``k`` always
belongs to copy ``k``. :class:`BatchedJointEnv` refuses any other shape.

:class:`BatchedJointEnv` gives it the interface of :class:`~sb3_deco.common.vec_env.joint.JointVecEnv`, so the
team loop uses either without knowing which.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_deco.common.utils import executed_box_action, flat_dim, joint_action_vector
from sb3_deco.common.vec_env.joint import (
    CopyAccess,
    JointStep,
    encoded_observation_space,
    flat_state_part,
    raise_early_exit,
    state_part_dim,
)

# Keys of a batched env's infos that are not per-copy scalars for the per-agent info dicts.
_NON_SCALAR_INFOS = ("final_obs", "done")


def is_batched_env(obj: Any) -> bool:
    """
    :param obj: an env, factory or anything else
    :return: whether it declares the batched interface.
    """
    return bool(getattr(obj, "is_batched", False))


class BatchedJointEnv(CopyAccess):
    """
    A batched env with the public interface of :class:`~sb3_deco.common.vec_env.joint.JointVecEnv`.

    The global state is always the concatenation of the flat observations in agent order
    (``uses_env_state = False``), as for envs that declare ``state_is_concat_obs``.

    :param env: the batched env (``is_batched = True``); its ``num_envs`` copies are the joint env's copies
    :raises ValueError: if ``env`` is not batched
    """

    uses_env_state = False

    def __init__(self, env: Any):
        if not is_batched_env(env):
            raise ValueError(f"{type(env).__name__} is not a batched env (no is_batched = True)")
        self.env = env
        self.env_name = type(env).__name__
        self.num_envs = int(env.num_envs)
        # For per-copy attribute access (AgentVecEnv.get_attr): every copy is the one batched env.
        self.envs = [env] * self.num_envs
        self.agents: list[str] = list(env.possible_agents)
        self.observation_spaces = [env.observation_space(a) for a in self.agents]
        for agent, space in zip(self.agents, self.observation_spaces, strict=True):
            if encoded_observation_space(agent, space) is not space:
                raise ValueError(f"{agent}'s {space}: a batched env must give flat (array) observations")
        self.raw_observation_spaces = self.observation_spaces
        #: the agents (indices) whose mean reward is ``r̄`` (see :class:`~sb3_deco.common.vec_env.joint.JointVecEnv`)
        self.team_indices: list[int] = list(range(len(self.agents)))
        self.action_spaces = [env.action_space(a) for a in self.agents]
        dim = sum(state_part_dim(sp) for sp in self.observation_spaces)
        self.raw_state_space: spaces.Space = spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.state_space: spaces.Space = self.raw_state_space
        self._seed: int | None = None
        self.obs: dict[str, np.ndarray] | None = None
        self.states: np.ndarray | None = None

    @property
    def state_dim(self) -> int:
        return flat_dim(self.state_space)

    def seed(self, seed: int | None) -> None:
        """
        :param seed: copy ``k`` is reset with ``seed + k`` at the next :meth:`reset` (the env's ``reset(seed=seed)``)
        """
        self._seed = seed

    def _state_rows(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate(
            [flat_state_part(sp, obs[a]) for a, sp in zip(self.agents, self.observation_spaces, strict=True)], axis=1
        )

    def reset(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """:return: agent -> ``(n_envs, *obs_shape)`` observations, and the flat global states"""
        obs, _ = self.env.reset(seed=self._seed)
        self._seed = None
        self.obs = {a: np.asarray(obs[a]) for a in self.agents}
        self.states = self._state_rows(self.obs)
        return self.obs, self.states

    def executed_action(self, index: int, action: np.ndarray) -> np.ndarray:
        """
        :param index: agent index
        :param action: ``(n_envs, ...)`` the policy's actions
        :return: the actions as executed (Box actions clipped to the bounds)
        """
        return executed_box_action(self.action_spaces[index], action)

    def _env_action(self, action: np.ndarray, index: int) -> np.ndarray:
        # The same casts as JointVecEnv makes per copy (int, or the Box dtype), on the whole batch.
        space = self.action_spaces[index]
        if isinstance(space, spaces.Discrete):
            return np.asarray(action).reshape(self.num_envs).astype(np.int64)
        return np.asarray(action, dtype=space.dtype)

    def step(self, actions: Sequence[np.ndarray]) -> JointStep:
        """
        :param actions: per agent (in agent order), ``(n_envs, ...)`` executed actions
        :return: the joint step; ended episodes are reset (by the env), and their final observations kept aside
        :raises ValueError: on a non-finite reward, or if agents of a copy do not end their episode together
        """
        assert self.obs is not None, "reset() must be called before step()"
        n = self.num_envs
        joint = joint_action_vector(self.action_spaces, actions)
        act = {a: self._env_action(actions[i], i) for i, a in enumerate(self.agents)}
        obs, rew, term, trunc, info = self.env.step(act)

        rewards = np.stack([np.asarray(rew[a], dtype=np.float64).reshape(n) for a in self.agents], axis=1)
        finite = np.isfinite(rewards)
        if not finite.all():
            bad = [a for i, a in enumerate(self.agents) if not finite[:, i].all()]
            copies = np.flatnonzero(~finite.all(axis=1)).tolist()
            raise ValueError(f"non-finite reward from agent(s) {bad} in env copies {copies}")
        team = rewards[:, self.team_indices].mean(axis=1)
        scores = np.asarray(info["team_reward"], dtype=np.float64).reshape(n) if "team_reward" in info else team.copy()

        term_flags = np.stack([np.asarray(term[a], dtype=bool).reshape(n) for a in self.agents], axis=1)
        trunc_flags = np.stack([np.asarray(trunc[a], dtype=bool).reshape(n) for a in self.agents], axis=1)
        done_flags = term_flags | trunc_flags
        dones = done_flags.all(axis=1)
        early = done_flags.any(axis=1) & ~dones
        if early.any():
            k = int(np.flatnonzero(early)[0])
            raise_early_exit([a for i, a in enumerate(self.agents) if done_flags[k, i]], self.agents, k)
        terminated = np.asarray(term_flags.any(axis=1))
        truncated = dones & ~terminated

        # Per-copy scalars (team_reward, occupied_landmarks, ...) into every agent's info dict, as python
        # scalars like the ParallelEnv copies of JointVecEnv give them.
        columns = {
            key: np.asarray(value).reshape(n).tolist()
            for key, value in info.items()
            if key not in _NON_SCALAR_INFOS and np.ndim(value) == 1 and np.shape(value)[0] == n
        }
        infos = [{a: {key: col[k] for key, col in columns.items()} for a in self.agents} for k in range(n)]

        self.obs = {a: np.asarray(obs[a]) for a in self.agents}
        self.states = self._state_rows(self.obs)
        terminal_obs = {a: np.zeros_like(self.obs[a]) for a in self.agents}
        terminal_states = np.zeros_like(self.states)
        ended = np.flatnonzero(dones)
        if ended.size:
            final = self._final_obs(info, ended)
            for a in self.agents:
                terminal_obs[a][ended] = final[a][ended]
            terminal_states[ended] = self._state_rows({a: terminal_obs[a][ended] for a in self.agents})
        return JointStep(
            obs=self.obs,
            states=self.states,
            rewards=rewards,
            team_rewards=team,
            scores=scores,
            joint_actions=joint,
            terminated=terminated,
            truncated=truncated,
            infos=infos,
            terminal_obs=terminal_obs,
            terminal_states=terminal_states,
        )

    def _final_obs(self, info: dict[str, Any], ended: np.ndarray) -> dict[str, np.ndarray]:
        """
        :return: agent -> ``(num_envs, *obs_shape)`` final observations, as the module doc's contract gives them
        :raises ValueError: naming the env and the agent, for a missing ``final_obs`` or one without a row per copy
        """
        name = self.env_name
        final = info.get("final_obs")
        if final is None:
            raise ValueError(
                f"{name}.step ended copies {ended.tolist()} but its infos have no 'final_obs': give agent -> "
                "(num_envs, *obs_shape) last observations (sb3_deco.common.vec_env.batched)"
            )
        assert self.obs is not None
        out = {}
        for a in self.agents:
            rows = np.asarray(final[a])
            if rows.shape != self.obs[a].shape:
                raise ValueError(
                    f"{name}'s infos['final_obs'][{a!r}] has shape {rows.shape}; it must hold a row for every copy, "
                    f"{self.obs[a].shape}, row k the last observation of copy k where copy k ended "
                    "(sb3_deco.common.vec_env.batched)"
                )
            out[a] = rows
        return out

    def close(self) -> None:
        self.env.close()
