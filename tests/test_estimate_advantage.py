"""Q-Deco with ``q_advantage="estimate"``: ``Q̃^i = r̂ + F^i``, the step's counterfactual from the reward estimate and
the critic ``F^i`` for what follows. The advantages and the critic's targets are recomputed here by substituting each
own action into the joint action by hand, on the rollout the learner has just finished."""

from typing import Any

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.baselines import QCentral
from sb3_deco.common.estimation.config import EstimatorConfig
from sb3_deco_envs.credit_bed import CreditBed

GAMMA = 0.9


class CheckedQDeco(QDeco):
    """Q-Deco that recomputes, right after its own ``finish_rollout``, what it should have found."""

    checked: list[dict[str, Any]]

    def finish_rollout(self) -> None:
        super().finish_rollout()
        buf = self.rollout_buffer
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
        block = self._own_block

        def expected_q(states: np.ndarray, obs: np.ndarray, joint: np.ndarray) -> np.ndarray:
            """Σ_b π(b | o) (r̂(s, (b, a^{-i})) + F(s, b)), the other agents' actions as given."""
            with th.no_grad():
                probs = self.policy.action_probabilities(self.policy.obs_to_tensor(obs)[0]).numpy()
                future = self.policy.critic_values(th.as_tensor(states, dtype=th.float32)).numpy()
            r_b = np.empty((len(states), n_actions))
            for b in range(n_actions):
                substituted = np.array(joint, copy=True)
                substituted[:, block] = np.eye(n_actions)[b]
                r_b[:, b] = self.estimator.team_estimate(states, substituted, self.mu)  # type: ignore[union-attr]
            return (probs * (r_b + future)).sum(axis=1), (probs * r_b).sum(axis=1), (probs * future).sum(axis=1)

        states, joint = buf.flat("states"), buf.flat("joint_actions")
        obs = buf.flat("observations").reshape(-1)
        actions = buf.flat("actions").reshape(-1).astype(np.int64)
        r_hat = self.estimator.team_estimate(states, joint, self.mu)  # type: ignore[union-attr]
        with th.no_grad():
            future = self.policy.critic_values(th.as_tensor(states, dtype=th.float32)).numpy()
        _, r_base, f_base = expected_q(states, obs, joint)
        f_taken = future[np.arange(len(actions)), actions]
        advantages = (r_hat - r_base) + (f_taken - f_base)
        # With gae_lambda=0 the critic's target is γ Q̃(s', a') inside an episode, γ Σ_b π Q̃(s_T, b) at a truncation.
        q_taken = r_hat + f_taken
        targets = np.zeros_like(r_hat)
        truncated = buf.flat("truncated").astype(bool)
        for t in range(len(r_hat) - 1):
            targets[t] = GAMMA * q_taken[t + 1]
        rows = np.flatnonzero(truncated)
        if rows.size:
            boot, _, _ = expected_q(
                buf.flat("terminal_states")[rows],
                buf.flat("terminal_obs")[rows].reshape(-1),
                buf.flat("terminal_joint_actions")[rows],
            )
            targets[rows] = GAMMA * boot
        self.checked.append(
            {"advantages": advantages, "targets": targets, "truncated": truncated, "buffer": buf.flat("advantages")}
        )
        np.testing.assert_allclose(buf.flat("advantages"), advantages, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(buf.flat("returns"), targets, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("form", ["joint", "terms"])
def test_the_estimate_advantage_is_the_steps_counterfactual_plus_the_critics_future(form):
    # One copy, horizon 4: the rollout of 8 steps holds two truncations, the last one at its end.
    team = DecoTeam(
        CheckedQDeco,
        lambda: CreditBed(n_agents=3, horizon=4),
        nx.cycle_graph(3),
        n_envs=1,
        seed=0,
        n_steps=8,
        batch_size=8,
        gamma=GAMMA,
        gae_lambda=0.0,
        q_advantage="estimate",
        estimator=EstimatorConfig(form=form, net_arch=[16]),
    )
    for model in team.models.values():
        model.checked = []
    team.learn(16)
    for model in team.models.values():
        assert len(model.checked) == 2
        record = model.checked[-1]
        assert record["truncated"].sum() == 2 and record["truncated"][-1]
        # The step's term is not zero: the check would otherwise hold for the critic's term alone.
        assert np.abs(record["advantages"]).max() > 1e-4


@pytest.mark.parametrize(
    ("algo", "kwargs"),
    [(VDeco, {}), (QCentral, {}), (QDeco, {"reward_source": "team"})],
    ids=["vdeco", "central", "team"],
)
def test_the_estimate_advantage_needs_a_truncated_q_critic_on_the_estimate(algo, kwargs):
    class Learner(algo):  # type: ignore[misc, valid-type]
        pass

    for key, value in kwargs.items():
        setattr(Learner, key, value)
    with pytest.raises(ValueError, match="q_advantage='estimate'"):
        DecoTeam(Learner, lambda: CreditBed(n_agents=2), nx.cycle_graph(2), seed=0, q_advantage="estimate")
