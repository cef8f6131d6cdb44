"""Q-Deco: decentralized counterfactual actor-critic on the action-value function (Alg. 1 of the paper)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.critics import CompatibleQCritic
from sb3_deco.common.agent.losses import counterfactual_baseline
from sb3_deco.common.agent.policies import DecoCnnPolicy, DecoPolicy


class QDeco(DecoOnPolicyAlgorithm):
    """
    Q-Deco, one agent's learner (Alg. 1 of Decentralized Counterfactual Multi-Agent Actor-Critic).

    Each agent keeps a critic ``Q̃^i(s, a^i)`` on its own action only, trained by SARSA / TD(λ) on
    ``r̂^i = R(s, a; λ^i)``, the consensus estimate of the team reward. The actor follows the truncated
    counterfactual advantage ``Ã^i = Q̃^i(s, a^i) − Σ_b π^i(b | o) Q̃^i(s, b)`` (Eq. 5). Since ``Q̃^i``
    takes only agent i's action, the baseline is the truncated state value: the credit assignment comes
    from the truncation, which averages out the other agents' actions (Definition 1), not from a
    COMA-style joint critic. With Box actions the critic reads the action, and the baseline is a Monte-Carlo
    mean over ``n_baseline_samples`` actions drawn from ``π^i`` (the compatible critic's is its value head,
    exactly; :mod:`sb3_deco.common.agent.critics` has the critic architectures).

    ``q_advantage`` chooses the first term of Eq. 5: ``"critic"`` uses ``Q̃^i(s, a^i)`` itself (the paper's
    form), ``"return"`` its TD(λ) target (the SARSA λ-return of ``r̂``), and ``"auto"`` (default) takes
    ``"return"``. Either way the baseline is the counterfactual one above. A critic's estimate of the own
    action's effect is small beside the state's and partly spurious early on, and normalised advantages amplify
    it: with Box actions every action component drifted into the squashing's saturation (stand-still) under
    ``"critic"``; on discrete Spread ``"critic"`` gained less than ``"return"``, and the joint critics' teams
    ended below the random policy; on the credit bed the two were level (docs/decisions.md has the numbers).

    ``q_advantage="estimate"`` (not the paper's) splits ``Q̃^i(s, a^i)`` at the step: the reward estimate gives the
    step's own counterfactual and the critic ``F^i(s, a^i)`` learns only what follows, from the targets
    ``y − r̂`` of the same TD(λ) returns ``y``::

        Ã^i = [r̂(s, a) − Σ_b π^i(b | o) r̂(s, (b, a^{-i}))] + [F^i(s, a^i) − Σ_b π^i(b | o) F^i(s, b)]

    the other agents' actions as they were taken (COMA's counterfactual, on the estimate rather than on a critic).
    With the per-agent terms (``EstimatorConfig(form="terms")``) the first bracket holds only the terms agent i's
    action enters. The bootstraps read a joint action drawn at the next state, as the joint critics' do.

    What is Q-Deco's own is :meth:`finish_rollout`: the critic's targets and Eq. 5's advantages. SB3's ``train()``
    then reads them, the same for every variant:
    :meth:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm.train`, whose loop is
    :func:`~sb3_deco.common.agent.update_loop.run_update`.

    Paper: Decentralized Counterfactual Multi-Agent Actor-Critic Algorithms, Sec. 4, Alg. 1.
    Train it through :class:`~sb3_deco.common.team.team.DecoTeam`; the parameters are those of
    :class:`~sb3_deco.common.agent.base_algorithm.DecoOnPolicyAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[DecoPolicy]]] = {"MlpPolicy": DecoPolicy, "CnnPolicy": DecoCnnPolicy}
    critic_kind = "q"
    supported_action_spaces_ = (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Box)

    @property
    def _advantage_source(self) -> str:
        return "return" if self.q_advantage == "auto" else self.q_advantage

    def _q_and_baseline(
        self,
        states: np.ndarray,
        obs: np.ndarray,
        joint: np.ndarray | None,
        actions: th.Tensor | None,
        own: th.Tensor | None = None,
    ) -> tuple[th.Tensor | None, th.Tensor]:
        """
        ``Q(s, a^i)`` of the given actions (when given) and the counterfactual baseline ``Σ_b π(b | o) Q(s, b)``:
        exact for Discrete actions, a Monte-Carlo mean over ``n_baseline_samples`` draws from ``π`` for Box.
        ``own`` is the compatible critic's input for ``actions`` where the caller has computed it already.
        """
        with th.no_grad():
            if self.joint_compatible_critic:
                return self._joint_compatible_q_and_baseline(states, own)
            obs_t = self._tensor(obs)
            distribution = self.policy.get_distribution(obs_t)
            if self.joint_critic:
                return self._joint_q_and_baseline(states, joint, distribution, actions is not None)
            x = self._critic_x(states, obs, joint)
            if not self._q_takes_action:
                q_all = self.policy.critic_values(x)
                baseline = counterfactual_baseline(q_all, distribution.distribution.probs)  # type: ignore[union-attr]
                taken = None if actions is None else q_all.gather(1, actions.long().view(-1, 1)).squeeze(1)
                return taken, baseline
            if isinstance(self.policy.critic, CompatibleQCritic):
                # E_{b∼π} h(x) · z_b = 0: the baseline is the value head, exactly.
                baseline = self.policy.critic.value(x).squeeze(1)
                if actions is None:
                    return None, baseline
                if own is None:
                    own = self.policy.standardised_actions(obs_t, actions)
                return self.q_values(x, actions, own), baseline
            draws = [self.q_values(x, distribution.sample()) for _ in range(self.n_baseline_samples)]
            baseline = th.stack(draws).mean(dim=0)
            return (None if actions is None else self.q_values(x, actions)), baseline

    def _joint_q_and_baseline(
        self, states: np.ndarray, joint: np.ndarray | None, distribution: Any, with_taken: bool
    ) -> tuple[th.Tensor | None, th.Tensor]:
        """
        A joint critic ``Q(s, a)`` in the canonical layout: the baseline ``Σ_b π^i(b | o) Q(s, (b, a^{-i}))``
        substitutes each own action ``b`` into agent i's block of ``a`` (COMA's counterfactual; a Monte-Carlo
        mean over draws from ``π^i`` for Box actions).
        """
        assert joint is not None
        s, a = self._tensor(states), self._tensor(joint)
        rows, probs = self._counterfactual_joint_actions(a, distribution)
        k = probs.shape[1]
        q_all = self.policy.critic_values(th.cat([s.repeat_interleave(k, dim=0), rows], dim=1)).reshape(len(s), k)
        baseline = counterfactual_baseline(q_all, probs)
        taken = self.policy.critic_values(th.cat([s, a], dim=1)).squeeze(1) if with_taken else None
        return taken, baseline

    def _counterfactual_joint_actions(self, joint: th.Tensor, distribution: Any) -> tuple[th.Tensor, th.Tensor]:
        """
        :param joint: ``(n, joint_action_dim)`` flat joint actions ``a``
        :param distribution: ``π^i`` at the agent's observations
        :return: ``(n · k, joint_action_dim)`` the joint actions ``(b, a^{-i})`` (row ``r`` of sample ``r // k``) and
            ``(n, k)`` the weights of the ``b``: every own action with its probability ``π^i(b | o)`` for Discrete
            actions, ``k = n_baseline_samples`` draws from ``π^i`` weighted ``1/k`` otherwise
        """
        n = len(joint)
        if isinstance(self.action_space, spaces.Discrete):
            k = int(self.action_space.n)
            own = th.eye(k, device=joint.device).repeat(n, 1)  # row r: own action r % k
            probs = distribution.distribution.probs
        else:
            k = self.n_baseline_samples
            draws = th.stack([distribution.sample() for _ in range(k)], dim=1)  # (n, k, ...)
            own = self.encode_own_actions(draws.reshape(n * k, *draws.shape[2:]))
            probs = th.full((n, k), 1.0 / k, device=joint.device)
        return self.substitute_own_action(joint.repeat_interleave(k, dim=0), own), probs

    def _estimate_baseline(self, states: np.ndarray, obs: np.ndarray, joint: np.ndarray) -> np.ndarray:
        """
        :return: ``(n,)`` the estimate's counterfactual baseline ``Σ_b π^i(b | o) r̂^i(s, (b, a^{-i}))``, the other
            agents' actions as they were
        """
        assert self.estimator is not None
        with th.no_grad():
            distribution = self.policy.get_distribution(self._tensor(obs))
            rows, probs = self._counterfactual_joint_actions(self._tensor(joint), distribution)
        k = probs.shape[1]
        r_all = self.estimator.team_estimate(np.repeat(states, k, axis=0), rows.cpu().numpy(), self.mu)
        return (r_all.reshape(len(states), k) * probs.cpu().numpy()).sum(axis=1)

    def _joint_compatible_q_and_baseline(
        self, states: np.ndarray, z: th.Tensor | None
    ) -> tuple[th.Tensor | None, th.Tensor]:
        """
        The joint compatible critic ``Q(s, z) = V(s) + Σ_j h_j(s) · z^j`` on every agent's standardised action
        ``z^j``. Each ``z^j`` has mean zero under ``π^j``, so agent i's counterfactual baseline
        ``E_{b∼π^i} Q(s, (b, a^{-i}))`` is ``Q(s, z) − h_i(s) · z^i`` exactly, and Eq. 5's advantage is
        ``h_i(s) · z^i``; without actions (``z`` None) it is ``E_{a∼π} Q(s, a) = V(s)``, the bootstrap.
        """
        critic = self.policy.critic
        assert isinstance(critic, CompatibleQCritic)
        s = self._tensor(states)
        value = critic.value(s).squeeze(1)
        if z is None:
            return None, value
        terms = critic.advantage(s) * z
        q_taken = value + terms.sum(dim=1)
        return q_taken, q_taken - terms[:, self._own_block].sum(dim=1)

    @property
    def _splits_step(self) -> bool:
        """Whether ``Q̃^i`` is split into the estimate of the step's reward and a critic of what follows."""
        return self.q_advantage == "estimate"

    def _expected_q(self, states: np.ndarray, obs: np.ndarray, joint: np.ndarray | None) -> np.ndarray:
        """:return: ``(n,)`` ``Σ_b π^i(b | o) Q̃^i(s, b)``, the bootstrap at the states given"""
        value = self._q_and_baseline(states, obs, joint, None)[1].cpu().numpy()
        if self._splits_step:
            assert joint is not None
            value = value + self._shift_reward(self._estimate_baseline(states, obs, joint))
        return value

    def finish_rollout(self) -> None:
        buf = self.rollout_buffer
        assert buf.last_obs is not None and buf.last_states is not None
        shape = (self.n_steps, self.n_envs)
        obs, states, joint = buf.flat("observations"), buf.flat("states"), buf.flat("joint_actions")
        actions = self._tensor(buf.flat("actions").reshape(-1, *(self.action_space.shape or ())))
        z = None
        if self.joint_compatible_critic:
            if buf.critic_actions is None:
                raise RuntimeError(
                    "a joint compatible critic reads every agent's standardised actions, which its team sets at the "
                    "rollout's end: train it through DecoTeam"
                )
            z = self._tensor(buf.flat("critic_actions"))
        elif isinstance(self.policy.critic, CompatibleQCritic):
            # The critic trains on the noise of the policy that acted, not of the one its own update moves.
            buf.critic_actions = self._standardised_rollout_actions()
            z = self._tensor(buf.flat("critic_actions"))
        q_taken_t, baseline = self._q_and_baseline(states, obs, joint, actions, z)
        assert q_taken_t is not None
        # Eq. 5: the truncated counterfactual advantage.
        advantages = (q_taken_t - baseline).cpu().numpy().reshape(shape)
        q_taken = q_taken_t.cpu().numpy().reshape(shape)
        step_rewards = self._shift_reward(self._training_rewards())
        rewards, values = step_rewards, q_taken
        if self._splits_step:
            # Q̃^i = r̂ + F^i: the critic holds only F^i, the value of what follows the step.
            values = q_taken + step_rewards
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
        _, returns = self._gae(rewards, values, last_values)
        buf.returns = returns
        if self._splits_step:
            buf.returns, buf.values = returns - step_rewards, q_taken.astype(np.float32)
            # Eq. 5 with Q̃^i = r̂ + F^i: the estimate's own counterfactual for the step, the critic's for the rest.
            immediate = step_rewards - self._shift_reward(self._estimate_baseline(states, obs, joint).reshape(shape))
            advantages = immediate + advantages
        elif self._advantage_source == "return":
            # Q(s, a^i) of Eq. 5 replaced by its TD(λ) target: the observed r̂ and the next state carry the
            # action's effect, which a Box-action critic's slope in a^i does not resolve (docs/decisions.md).
            advantages = returns - baseline.cpu().numpy().reshape(shape)
        buf.advantages = advantages.astype(np.float32)
        self.logger.record("deco/critic_reward_mean", float(rewards.mean()))


class QDecoJointCritic(QDeco):
    """
    Q-Deco with a COMA-style joint critic ``Q^i(s, a)`` per agent instead of the truncated ``Q̃^i(s, a^i)``:
    the same consensus estimate ``r̂^i = R(s, a; λ^i)`` and ``μ``, and the advantage
    ``Q^i(s, a) − Σ_b π^i(b | o) Q^i(s, (b, a^{-i}))``, with the critic class of
    :class:`~sb3_deco.baselines.QCentral`.

    Not one of the paper's algorithms. It separates what consensus costs from what the truncated critic's class
    costs. On the random MDP's realisable instance, Q-Deco's estimator explains R² ≈ 0.9 of ``r̄`` with
    ``estimator_step="nlms"``, yet Q-Deco closes a fraction of Q-Central's gap; with this critic it closes about
    as much as Q-Central (docs/studies/linear.md).
    """

    joint_critic = True
