"""V-Deco: decentralized counterfactual actor-critic on the state-value function (Alg. 2 of the paper)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.policies import DecoCnnPolicy, DecoPolicy
from sb3_deco.common.estimation.estimator import Estimator, estimator_part
from sb3_deco.common.utils import flatten_batch


class VDeco(DecoOnPolicyAlgorithm):
    """
    V-Deco, one agent's learner (Alg. 2 of Decentralized Counterfactual Multi-Agent Actor-Critic).

    The critic ``V^i(s)`` learns from ``r̂^i = R(s, a; λ^i)``, the consensus estimate of the team reward.
    A truncated reward model ``R(s, a^i; ζ^i)``, on the agent's own action, is fitted to ``r̂^i`` and
    drives the actor through Eq. 8: ``Ã^i = R(s, a^i; ζ^i) − μ^i + V(s') − V(s)`` (with γ in the
    discounted objective, and GAE(λ) over steps). Alg. 2's listing fits ``ζ`` and then uses the TD error
    instead; we follow Eq. 8, which is what makes the advantage counterfactual.

    What is V-Deco's own is :meth:`finish_rollout`: the fit of ``ζ``, the critic's targets and Eq. 8's advantages.
    SB3's ``train()`` then reads them, the same for every variant:
    :meth:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm.train`, whose loop is
    :func:`~sb3_deco.common.agent.update_loop.run_update`.

    Paper: Decentralized Counterfactual Multi-Agent Actor-Critic Algorithms, Sec. 4, Alg. 2 and Eq. 8.
    Train it through :class:`~sb3_deco.common.team.team.DecoTeam`; the parameters are those of
    :class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[DecoPolicy]]] = {"MlpPolicy": DecoPolicy, "CnnPolicy": DecoCnnPolicy}
    critic_kind = "v"
    supported_action_spaces_ = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Box)

    #: Whether the actor's reward is the truncated ``R(s, a^i; ζ)`` (V-Deco) or another signal (baselines).
    uses_truncated_estimator: ClassVar[bool] = True

    #: The truncated ``R(s, a^i; ζ)``: a second estimator of the learner's class, on the own action.
    truncated: Estimator | None

    def _setup_estimators(self) -> None:
        super()._setup_estimators()
        self.truncated = None
        if self.uses_truncated_estimator:
            assert self.joint_action_spaces is not None
            config = self.estimator_config
            self.truncated = self.estimator_class(
                config,
                self.state_dim,
                self.joint_action_spaces,
                self.agent_index,
                config.seed + 1 + self.agent_index,  # type: ignore[operator]  # set (agent_setup)
                self.device,
                joint=False,
            )

    truncated_estimator = estimator_part("truncated", "network", "The network of ``truncated``, R(s, a^i; ζ^i).")
    truncated_optimizer = estimator_part("truncated", "optimizer", "The optimiser of ``truncated``.")

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "truncated"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        if self.uses_truncated_estimator:
            state_dicts = [*state_dicts, "truncated_estimator", "truncated_optimizer"]
        return state_dicts, tensors

    def _values(self, states: np.ndarray, obs: np.ndarray) -> np.ndarray:
        with th.no_grad():
            return self.policy.critic_values(self._critic_x(states, obs)).squeeze(1).cpu().numpy()

    def finish_rollout(self) -> None:
        r_hat = self._training_rewards()
        fit = self.truncated_fit_data(r_hat)
        if fit is not None:
            assert self.truncated is not None
            self.record_truncated_fit(self.truncated.fit(*fit))
        self.finish_rollout_with(r_hat)

    def truncated_fit_data(self, r_hat: np.ndarray) -> tuple[th.Tensor, th.Tensor, int] | None:
        """
        The data of line 8 of Alg. 2: ``R(s, a^i; ζ^i)`` is fitted to ``r̂^i`` on the rollout's states and own
        actions. It draws no random numbers, and sets the learning rate of ``ζ``'s optimiser.

        :meth:`finish_rollout` is this, the fit, :meth:`record_truncated_fit` and :meth:`finish_rollout_with`; a team
        of alike V-Deco agents runs the four steps itself, with one stacked fit for all of them
        (:func:`~sb3_deco.common.team.fits.finish_rollouts`). A subclass that overrides
        :meth:`finish_rollout` is run through it instead, agent by agent.

        :param r_hat: ``(n_steps, n_envs)`` the critic's reward
        :return: the fit's inputs, targets and number of samples to draw; None where the actor's reward is
            another signal (the baselines)
        """
        if self.truncated is None:
            return None
        self.truncated.set_rate(self._step)
        targets = self._tensor(r_hat.reshape(-1).astype(np.float32))
        return self._truncated_inputs(), targets, self.truncated.epochs * len(targets)

    def _truncated_inputs(self) -> th.Tensor:
        """:return: ``(n_steps * n_envs, state_dim + own action size)`` the inputs ``[s, a^i]`` of ``R(s, a^i; ζ)``"""
        buf = self.rollout_buffer
        # As executed (squashed Box actions, shifted Discrete ones), like the joint action that R(s, a; λ) reads.
        own_actions = self.executed_actions(buf.flat("actions").reshape(-1, *(self.action_space.shape or ())))
        own = flatten_batch(self.action_space, own_actions)
        return self._tensor(np.concatenate([buf.flat("states"), own], axis=1))

    def record_truncated_fit(self, loss: float) -> None:
        """
        :param loss: the mean squared error of ``ζ``'s fit, logged; ``ζ`` is then checked to be finite
        """
        self.logger.record("deco/truncated_estimator_loss", loss)
        self.check_finite(self.truncated_estimator, "reward estimator", "the truncated R(s, a^i; ζ) after its fit")

    def finish_rollout_with(self, r_hat: np.ndarray) -> None:
        """
        The rest of the rollout's end, once ``ζ`` is fitted: the critic's targets from ``r̂`` and the actor's
        advantages from its reward (Eq. 8).

        :param r_hat: ``(n_steps, n_envs)`` the critic's reward
        """
        buf = self.rollout_buffer
        assert buf.last_obs is not None and buf.last_states is not None
        shape = (self.n_steps, self.n_envs)
        obs, states = buf.flat("observations"), buf.flat("states")
        values = self._values(states, obs).reshape(shape)
        last_values = self._values(buf.last_states, buf.last_obs)
        truncated = buf.flat("truncated")
        boot = np.zeros(truncated.shape[0], dtype=np.float32)
        if truncated.any():
            boot[truncated] = self._values(buf.flat("terminal_states")[truncated], buf.flat("terminal_obs")[truncated])
        boot = self._gae_gamma * boot.reshape(shape)

        _, returns = self._gae(self._shift_reward(r_hat) + boot, values, last_values)
        actor_rewards = self._actor_rewards(r_hat).reshape(shape)
        advantages, _ = self._gae(self._shift_reward(actor_rewards) + boot, values, last_values)
        buf.values = values.astype(np.float32)
        buf.returns = returns
        buf.advantages = advantages
        self.logger.record("deco/critic_reward_mean", float(r_hat.mean()))

    def _actor_rewards(self, r_hat: np.ndarray) -> np.ndarray:
        """
        The reward in the actor's TD advantage: for V-Deco the truncated ``R(s, a^i; ζ^i)`` of Eq. 8, fitted to
        ``r̂`` (:meth:`truncated_fit_data`).

        :param r_hat: ``(n_steps, n_envs)`` the critic's reward
        :return: the actor's reward, same shape
        """
        assert self.truncated is not None
        return self.truncated.predict(self._truncated_inputs())
