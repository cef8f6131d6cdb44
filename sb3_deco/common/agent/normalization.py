"""Opt-in running normalisation of what the networks read and of the rewards they train on.

In the spirit of SB3's ``VecNormalize``, but per agent, so that each agent's statistics are saved in its own zip and
used by its ``predict``:

- ``obs``: the agent's own observation (the actor's input), standardised with running per-feature statistics and
  clipped to ``±clip_obs``; the global state (the critics' and estimators' input) likewise. Every agent updates its
  state statistics from the same states, so all hold the same ones, and the critics and ``λ`` that consensus mixes
  read the same normalised input in every agent. Only non-image ``Box`` observations are standardised; images are
  scaled by the policy (``/255``) and discrete observations are one-hot.
- ``reward``: rewards divided by one **team-wide** scale, ``sqrt`` of the mean over agents of the running variance
  of each agent's per-step private reward (``reward_statistic="step"``, the default) or of its discounted return
  (``"return"``, what ``VecNormalize`` uses), then clipped to ``±clip_reward``. On Spread the return statistic
  shrank the rewards about 15× and the team learned worse than random at 100k steps (docs/decisions.md); the
  per-step one keeps rewards near unit size and learned as without normalisation. A per-agent scale would break
  the estimator: consensus averages what the agents fit, so ``R(s, a; λ)`` would converge to
  ``mean_i r^i / σ_i``, which is not a multiple of ``r̄``. With one scale it converges to ``r̄ / σ``. In a
  decentralised deployment the agents agree on that scalar the way they agree on ``λ``, by averaging it with their
  neighbours; in one process the team takes the mean directly, the consensus fixed point.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.running_mean_std import RunningMeanStd

#: ``normalize=True`` means these; a dict overrides some of them.
NORMALIZE_DEFAULTS: dict[str, Any] = {
    "obs": True,
    "reward": True,
    "clip_obs": 10.0,
    "clip_reward": 10.0,
    "epsilon": 1e-8,
    "reward_statistic": "step",
}
REWARD_STATISTICS = ("step", "return")


def normalize_config(normalize: bool | dict[str, Any] | None) -> dict[str, Any] | None:
    """
    :param normalize: ``False``/``None`` (off), ``True`` (:data:`NORMALIZE_DEFAULTS`) or a dict of some of its keys
    :return: the full configuration, or ``None`` when off
    :raises ValueError: for unknown keys or a non-positive clip
    """
    if normalize is None or normalize is False:
        return None
    if normalize is True:
        return dict(NORMALIZE_DEFAULTS)
    if not isinstance(normalize, dict):
        raise TypeError(f"normalize must be a bool or a dict of {sorted(NORMALIZE_DEFAULTS)}, got {normalize!r}")
    unknown = set(normalize) - set(NORMALIZE_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown normalize keys {sorted(unknown)}; the keys are {sorted(NORMALIZE_DEFAULTS)}")
    config = {**NORMALIZE_DEFAULTS, **normalize}
    if config["reward_statistic"] not in REWARD_STATISTICS:
        raise ValueError(f"normalize['reward_statistic'] must be one of {REWARD_STATISTICS}")
    for key in ("clip_obs", "clip_reward", "epsilon"):
        if not float(config[key]) > 0:
            raise ValueError(f"normalize[{key!r}] must be positive, got {config[key]!r}")
    return config


class AgentNormalizer:
    """
    One agent's running statistics: its own observation, the global state and its private reward (or return).

    :param observation_space: the agent's (encoded) observation space; only a non-image ``Box`` is standardised
    :param state_dim: size of the flat global state
    :param gamma: discount of the return (``reward_statistic="return"``)
    :param config: from :func:`normalize_config`
    """

    def __init__(self, observation_space: spaces.Space, state_dim: int, gamma: float, config: dict[str, Any]):
        self.config = config
        standardise_obs = (
            config["obs"] and isinstance(observation_space, spaces.Box) and not is_image_space(observation_space)
        )
        self.obs_rms = RunningMeanStd(shape=observation_space.shape or ()) if standardise_obs else None
        self.state_rms = RunningMeanStd(shape=(state_dim,)) if config["obs"] else None
        self.ret_rms = RunningMeanStd(shape=()) if config["reward"] else None
        self.gamma = gamma
        self.returns: np.ndarray = np.zeros(0)
        #: The team's reward scale, set by :func:`set_team_reward_scale` (1 until the first rewards).
        self.reward_scale = 1.0

    def _standardise(self, x: np.ndarray, rms: RunningMeanStd | None) -> np.ndarray:
        if rms is None:
            return x
        clip = self.config["clip_obs"]
        return np.clip((x - rms.mean) / np.sqrt(rms.var + self.config["epsilon"]), -clip, clip).astype(np.float32)

    def obs(self, obs: np.ndarray) -> np.ndarray:
        """:return: the observation (one or a batch) as the actor reads it"""
        return self._standardise(np.asarray(obs), self.obs_rms) if self.obs_rms is not None else obs

    def state(self, states: np.ndarray) -> np.ndarray:
        """:return: the global states ``(n, state_dim)`` as the critics and estimators read them"""
        return self._standardise(np.asarray(states), self.state_rms) if self.state_rms is not None else states

    def update_inputs(self, obs: np.ndarray, states: np.ndarray) -> None:
        """Fold a batch of new observations ``(n, *obs_shape)`` and states ``(n, state_dim)`` into the statistics."""
        if self.obs_rms is not None:
            self.obs_rms.update(np.asarray(obs, dtype=np.float64))
        if self.state_rms is not None:
            self.state_rms.update(np.asarray(states, dtype=np.float64))

    def update_returns(self, rewards: np.ndarray, dones: np.ndarray) -> None:
        """Fold one step's private rewards ``(n_envs,)`` into the statistic that sets the reward scale."""
        if self.ret_rms is None:
            return
        if self.returns.shape != rewards.shape:  # first step, or a reloaded agent with another n_envs
            self.returns = np.zeros(rewards.shape)
        self.returns = self.returns * self.gamma + rewards
        self.ret_rms.update(self.returns if self.config.get("reward_statistic") == "return" else rewards)
        self.returns[np.asarray(dones, dtype=bool)] = 0.0

    def scale_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """:return: rewards in the units the critics and estimators train on"""
        if self.ret_rms is None:
            return rewards
        clip = self.config["clip_reward"]
        return np.clip(rewards / self.reward_scale, -clip, clip).astype(np.float32)

    def __getstate__(self) -> dict[str, Any]:
        # The running return is rollout state, not a statistic: a reloaded agent starts a fresh one.
        return {**self.__dict__, "returns": np.zeros(0)}


def set_team_reward_scale(normalizers: list[AgentNormalizer]) -> float:
    """
    Give every agent the team's reward scale ``sqrt(mean_i Var^i + ε)`` (see the module doc).

    :param normalizers: the team's agents' normalisers
    :return: the scale
    """
    rms = [n.ret_rms for n in normalizers if n.ret_rms is not None]
    if not rms:
        return 1.0
    scale = float(np.sqrt(np.mean([r.var for r in rms]) + normalizers[0].config["epsilon"]))
    for n in normalizers:
        n.reward_scale = scale
    return scale
