"""Small helpers shared by the team and the algorithms."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces

SUPPORTED_ACTION_SPACES = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Box)


def flat_dim(space: spaces.Space) -> int:
    """
    :param space: a Discrete, MultiDiscrete, MultiBinary or Box space
    :return: the size of its flat float encoding (one-hot for discrete parts)
    """
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.MultiDiscrete):
        return int(np.sum(space.nvec))
    if isinstance(space, (spaces.MultiBinary, spaces.Box)):
        return int(np.prod(space.shape))
    raise ValueError(f"unsupported space {space}: use Discrete, MultiDiscrete, MultiBinary or Box")


def flatten_batch(space: spaces.Space, batch: np.ndarray) -> np.ndarray:
    """
    Encode a batch of elements of ``space`` as flat float32 vectors.

    Discrete values become one-hot (so that every agent's consensus model reads the same encoding);
    Box values are flattened as they are.

    :param space: the space the elements belong to
    :param batch: ``(n, *shape)`` elements
    :return: ``(n, flat_dim(space))`` float32
    """
    batch = np.asarray(batch)
    n = batch.shape[0]
    if isinstance(space, spaces.Discrete):
        out = np.zeros((n, int(space.n)), dtype=np.float32)
        out[np.arange(n), batch.reshape(n).astype(np.int64) - int(space.start)] = 1.0
        return out
    if isinstance(space, spaces.MultiDiscrete):
        parts = []
        starts = np.asarray(getattr(space, "start", np.zeros_like(space.nvec))).reshape(-1)
        for k, size in enumerate(space.nvec.reshape(-1)):
            part = np.zeros((n, int(size)), dtype=np.float32)
            part[np.arange(n), batch.reshape(n, -1)[:, k].astype(np.int64) - int(starts[k])] = 1.0
            parts.append(part)
        return np.concatenate(parts, axis=1)
    if isinstance(space, (spaces.MultiBinary, spaces.Box)):
        return batch.reshape(n, -1).astype(np.float32)
    raise ValueError(f"unsupported space {space}: use Discrete, MultiDiscrete, MultiBinary or Box")


def encode_policy_actions(space: spaces.Space, actions: th.Tensor) -> th.Tensor:
    """
    The torch twin of :func:`flatten_batch` for policy-space actions of the discrete kinds (0-based indices, as
    SB3's distributions sample them): one-hot per factor for Discrete / MultiDiscrete, 0/1 floats for MultiBinary.

    :param space: a Discrete, MultiDiscrete or MultiBinary space
    :param actions: ``(n, ...)`` sampled or stored actions
    :return: ``(n, flat_dim(space))`` float32
    """
    n = actions.shape[0]
    if isinstance(space, spaces.Discrete):
        return th.nn.functional.one_hot(actions.long().reshape(n), int(space.n)).float()
    if isinstance(space, spaces.MultiDiscrete):
        factors = actions.long().reshape(n, -1)
        sizes = [int(k) for k in space.nvec.reshape(-1)]
        return th.cat([th.nn.functional.one_hot(factors[:, k], size) for k, size in enumerate(sizes)], dim=1).float()
    if isinstance(space, spaces.MultiBinary):
        return actions.reshape(n, -1).float()
    raise ValueError(f"no discrete encoding for {space}")


def joint_action_vector(action_spaces: Sequence[spaces.Space], actions: Sequence[np.ndarray]) -> np.ndarray:
    """
    :param action_spaces: each agent's action space, in agent order
    :param actions: each agent's ``(n_envs, ...)`` executed actions (clipped for Box)
    :return: ``(n_envs, Σ_i flat_dim)`` the joint action ``a`` as one vector per env
    """
    return np.concatenate([flatten_batch(sp, a) for sp, a in zip(action_spaces, actions, strict=True)], axis=1)


def executed_box_action(space: spaces.Space, action: np.ndarray) -> np.ndarray:
    """
    :param space: an agent's action space
    :param action: ``(n_envs, ...)`` actions
    :return: Box actions clipped to the bounds, as an env executes them; other actions unchanged
    """
    if isinstance(space, spaces.Box):
        return np.clip(action, space.low, space.high)
    return action


def track_average(mu: float | th.Tensor, target: float | th.Tensor, rate: float) -> float | th.Tensor:
    """
    The average-reward estimate's step ``μ̃ = μ + α_μ (r − μ)`` (Alg. 1 and 2, line 7).

    :param mu: the current estimate(s)
    :param target: the reward (mean over the rollout)
    :param rate: ``α_μ``
    """
    return mu + rate * (target - mu)
