"""Q-Deco: decentralized counterfactual actor-critic on the action-value function (Alg. 1 of the paper)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_deco.common.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.policies import DecoPolicy


def counterfactual_baseline(q_values: th.Tensor, probs: th.Tensor) -> th.Tensor:
    """
    :param q_values: ``(batch, n_actions)`` ``Q̃(s, b)`` for every own action ``b``
    :param probs: ``(batch, n_actions)`` ``π(b | o)``
    :return: ``(batch,)`` the baseline of Eq. 5, ``Σ_b π(b | o) Q̃(s, b)``
    """
    return (probs * q_values).sum(dim=1)


def counterfactual_advantage(q_values: th.Tensor, probs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    The truncated counterfactual advantage of Eq. 5: ``Ã(s, a^i) = Q̃(s, a^i) − Σ_b π(b | o) Q̃(s, b)``.

    By construction ``Σ_b π(b | o) Ã(s, b) = 0``.

    :param q_values: ``(batch, n_actions)`` ``Q̃(s, b)`` for every own action ``b``
    :param probs: ``(batch, n_actions)`` ``π(b | o)``
    :param actions: ``(batch,)`` the actions taken
    :return: ``(batch,)`` the advantages of the actions taken
    """
    return q_values.gather(1, actions.long().view(-1, 1)).squeeze(1) - counterfactual_baseline(q_values, probs)


class QDeco(DecoOnPolicyAlgorithm):
    """
    Q-Deco, one agent's learner (Alg. 1 of Decentralized Counterfactual Multi-Agent Actor-Critic).

    Each agent keeps a critic ``Q̃^i(s, a^i)`` on its own action only, trained by SARSA / TD(λ) on
    ``r̂^i = R(s, a; λ^i)``, the consensus estimate of the team reward. The actor follows the truncated
    counterfactual advantage ``Ã^i = Q̃^i(s, a^i) − Σ_b π^i(b | o) Q̃^i(s, b)`` (Eq. 5). Since ``Q̃^i``
    takes only agent i's action, the baseline is the truncated state value: the credit assignment comes
    from the truncation, which averages out the other agents' actions (Definition 1), not from a
    COMA-style joint critic. With Box actions the critic reads the action, and the baseline is a Monte-Carlo
    mean over ``n_baseline_samples`` actions drawn from ``π^i``.

    Paper: Decentralized Counterfactual Multi-Agent Actor-Critic Algorithms, Sec. 4, Alg. 1.
    Train it through :class:`~sb3_deco.common.team.DecoTeam`; the parameters are those of
    :class:`~sb3_deco.common.base_algorithm.DecoOnPolicyAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[DecoPolicy]]] = {"MlpPolicy": DecoPolicy}
    critic_kind = "q"
    supported_action_spaces_ = (spaces.Discrete, spaces.Box)

    def _q_and_baseline(
        self, states: np.ndarray, obs: np.ndarray, joint: np.ndarray | None, actions: th.Tensor | None
    ) -> tuple[th.Tensor | None, th.Tensor]:
        """
        ``Q(s, a^i)`` of the given actions (when given) and the counterfactual baseline ``Σ_b π(b | o) Q(s, b)``:
        exact for Discrete actions, a Monte-Carlo mean over ``n_baseline_samples`` draws from ``π`` for Box.
        """
        with th.no_grad():
            x = self._critic_x(states, obs, joint)
            distribution = self.policy.get_distribution(self._tensor(obs))
            if not self._q_takes_action:
                q_all = self.policy.critic_values(x)
                baseline = counterfactual_baseline(q_all, distribution.distribution.probs)  # type: ignore[union-attr]
                taken = None if actions is None else q_all.gather(1, actions.long().view(-1, 1)).squeeze(1)
                return taken, baseline
            draws = [self.q_values(x, distribution.sample()) for _ in range(self.n_baseline_samples)]
            baseline = th.stack(draws).mean(dim=0)
            return (None if actions is None else self.q_values(x, actions)), baseline

    def finish_rollout(self) -> None:
        buf = self.rollout_buffer
        assert buf.last_obs is not None and buf.last_states is not None
        shape = (self.n_steps, self.n_envs)
        obs, states, joint = buf.flat("observations"), buf.flat("states"), buf.flat("joint_actions")
        actions = self._tensor(buf.flat("actions").reshape(-1, *(self.action_space.shape or ())))
        q_taken_t, baseline = self._q_and_baseline(states, obs, joint, actions)
        assert q_taken_t is not None
        # Eq. 5: the truncated counterfactual advantage.
        advantages = (q_taken_t - baseline).cpu().numpy().reshape(shape)
        q_taken = q_taken_t.cpu().numpy().reshape(shape)
        rewards = self._shift_reward(self._training_rewards())
        truncated = buf.flat("truncated")
        if truncated.any():
            boot = np.zeros(truncated.shape[0], dtype=np.float32)
            boot[truncated] = (
                self._q_and_baseline(
                    buf.flat("terminal_states")[truncated],
                    buf.flat("terminal_obs")[truncated],
                    buf.flat("terminal_joint_actions")[truncated],
                    None,
                )[1]
                .cpu()
                .numpy()
            )
            rewards = rewards + self._gae_gamma * boot.reshape(shape)
        # SARSA inside the rollout (values are Q of the taken actions); the expected value at its end.
        last_values = self._q_and_baseline(buf.last_states, buf.last_obs, buf.last_joint_actions, None)[1]
        _, returns = self._gae(rewards, q_taken, last_values.cpu().numpy())
        buf.returns = returns
        buf.advantages = advantages.astype(np.float32)
        self.logger.record("deco/critic_reward_mean", float(rewards.mean()))
