"""Q-Deco: decentralized counterfactual actor-critic on the action-value function (Alg. 1 of the paper)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch as th

from sb3_deco.common.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.policies import DecoPolicy


def counterfactual_advantage(q_values: th.Tensor, probs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    The truncated counterfactual advantage of Eq. 5: ``Ã(s, a^i) = Q̃(s, a^i) − Σ_b π(b | o) Q̃(s, b)``.

    By construction ``Σ_b π(b | o) Ã(s, b) = 0``.

    :param q_values: ``(batch, n_actions)`` ``Q̃(s, b)`` for every own action ``b``
    :param probs: ``(batch, n_actions)`` ``π(b | o)``
    :param actions: ``(batch,)`` the actions taken
    :return: ``(batch,)`` the advantages of the actions taken
    """
    baseline = (probs * q_values).sum(dim=1)
    return q_values.gather(1, actions.long().view(-1, 1)).squeeze(1) - baseline


class QDeco(DecoOnPolicyAlgorithm):
    """
    Q-Deco, one agent's learner (Alg. 1 of Decentralized Counterfactual Multi-Agent Actor-Critic).

    Each agent keeps a critic ``Q̃^i(s, a^i)`` on its own action only, trained by SARSA / TD(λ) on
    ``r̂^i = R(s, a; λ^i)``, the consensus estimate of the team reward. The actor follows the truncated
    counterfactual advantage ``Ã^i = Q̃^i(s, a^i) − Σ_b π^i(b | o) Q̃^i(s, b)`` (Eq. 5). Since ``Q̃^i``
    takes only agent i's action, the baseline is the truncated state value: the credit assignment comes
    from the truncation, which averages out the other agents' actions (Definition 1), not from a
    COMA-style joint critic.

    Paper: Decentralized Counterfactual Multi-Agent Actor-Critic Algorithms, Sec. 4, Alg. 1.
    Train it through :class:`~sb3_deco.common.team.DecoTeam`; the parameters are those of
    :class:`~sb3_deco.common.base_algorithm.DecoOnPolicyAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[DecoPolicy]]] = {"MlpPolicy": DecoPolicy}
    critic_kind = "q"

    def _q_all(self, states: np.ndarray, obs: np.ndarray, joint: np.ndarray | None = None) -> th.Tensor:
        with th.no_grad():
            return self.policy.critic_values(self._critic_x(states, obs, joint))

    def _expected_q(self, states: np.ndarray, obs: np.ndarray, joint: np.ndarray | None = None) -> np.ndarray:
        """``Σ_b π(b | o) Q(s, b)``: the bootstrap where the next action was not sampled."""
        with th.no_grad():
            probs = self.policy.action_probabilities(self._tensor(obs))
            return (probs * self._q_all(states, obs, joint)).sum(dim=1).cpu().numpy()

    def finish_rollout(self) -> None:
        buf = self.rollout_buffer
        assert buf.last_obs is not None and buf.last_states is not None
        shape = (self.n_steps, self.n_envs)
        obs, states, joint = buf.flat("observations"), buf.flat("states"), buf.flat("joint_actions")
        actions = th.as_tensor(buf.flat("actions").reshape(-1), device=self.device)
        with th.no_grad():
            q_all = self._q_all(states, obs, joint)
            probs = self.policy.action_probabilities(self._tensor(obs))
            advantages = counterfactual_advantage(q_all, probs, actions).cpu().numpy().reshape(shape)
            q_taken = q_all.gather(1, actions.long().view(-1, 1)).squeeze(1).cpu().numpy().reshape(shape)
        rewards = self._shift_reward(self._training_rewards())
        truncated = buf.flat("truncated")
        if truncated.any():
            boot = np.zeros(truncated.shape[0], dtype=np.float32)
            boot[truncated] = self._expected_q(
                buf.flat("terminal_states")[truncated],
                buf.flat("terminal_obs")[truncated],
                buf.flat("terminal_joint_actions")[truncated],
            )
            rewards = rewards + self._gae_gamma * boot.reshape(shape)
        # SARSA inside the rollout (values are Q of the taken actions); the expected value at its end.
        last_values = self._expected_q(buf.last_states, buf.last_obs, buf.last_joint_actions)
        _, returns = self._gae(rewards, q_taken, last_values)
        buf.returns = returns
        buf.advantages = advantages.astype(np.float32)
        self.logger.record("deco/critic_reward_mean", float(rewards.mean()))
