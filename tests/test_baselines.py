"""The comparison algorithms: what each one trains on and what crosses an edge."""

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QCentral, QDecentral, QIndependent, VCentral, VDecentral, VIndependent
from sb3_deco.qdeco.qdeco import counterfactual_advantage
from tests.conftest import TinyTeamEnv

SMALL = dict(n_steps=8, batch_size=16, n_epochs=2, estimator_batch_size=16, estimator_epochs=2)


def make(algo, **kwargs):
    return DecoTeam(algo, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=2, seed=0, **{**SMALL, **kwargs})


def test_q_central_critics_are_per_agent_and_learn_the_team_reward():
    team = make(QCentral).learn(48)
    # Each agent's joint critic reads (s, a^{-i}): a different layout per agent, so they are not shared.
    assert len({id(m.policy.critic) for m in team.models.values()}) == 3
    model = team.models["agent_1"]
    np.testing.assert_array_equal(model._training_rewards(), model.rollout_buffer.team_rewards)


def test_v_central_shares_one_critic_trained_on_the_team_reward(tmp_path):
    algo = VCentral
    team = make(algo).learn(48)
    critics = {id(m.policy.critic) for m in team.models.values()}
    assert len(critics) == 1
    assert [m.trains_critic for m in team.models.values()] == [True, False, False]
    buf = team.models["agent_2"].rollout_buffer
    np.testing.assert_array_equal(team.models["agent_2"]._training_rewards(), buf.team_rewards)
    team.save(str(tmp_path / "c"))
    loaded = DecoTeam.load(str(tmp_path / "c"), env=lambda: TinyTeamEnv())
    assert len({id(m.policy.critic) for m in loaded.models.values()}) == 1
    first = th.nn.utils.parameters_to_vector(team.models["agent_0"].policy.critic.parameters())
    again = th.nn.utils.parameters_to_vector(loaded.models["agent_2"].policy.critic.parameters())
    assert th.equal(first, again)


def test_q_central_advantage_is_coma_counterfactual_on_the_joint_critic():
    team = make(QCentral, n_epochs=0).learn(16)
    model = team.models["agent_1"]
    buf = model.rollout_buffer
    states, joint = buf.flat("states"), buf.flat("joint_actions")
    # agent_1's own block is columns 2:4 of the one-hot joint action; the critic sees the others' columns.
    x = th.as_tensor(np.concatenate([states, joint[:, [0, 1, 4, 5]]], axis=1))
    with th.no_grad():
        q = model.policy.critic_values(x)
        probs = model.policy.action_probabilities(th.as_tensor(buf.flat("observations")))
    actions = th.as_tensor(buf.flat("actions").reshape(-1))
    np.testing.assert_allclose(buf.advantages.reshape(-1), counterfactual_advantage(q, probs, actions), atol=1e-6)
    assert model.policy.critic_input_dim == states.shape[1] + 4


@pytest.mark.parametrize("algo", [QDecentral, VDecentral])
def test_decentral_variants_mix_critics_and_keep_mu_local(algo):
    team = make(algo, objective="average", consensus_kwargs={"rounds": 60}).learn(64)
    models = list(team.models.values())
    critics = [th.nn.utils.parameters_to_vector(m.policy.critic.parameters()).detach() for m in models]
    # The critics are trained locally in train(), then mixed before the next rollout: close, not equal.
    spread = max(float((c - critics[0]).norm()) for c in critics)
    assert spread < 0.5 * float(critics[0].norm())
    assert len({m.mu for m in models}) == 3, "μ^i stays local"
    np.testing.assert_array_equal(models[0]._training_rewards(), models[0].rollout_buffer.private_rewards)
    assert algo.uses_reward_estimator == (algo is VDecentral)


@pytest.mark.parametrize("algo", [QIndependent, VIndependent])
def test_independent_variants_exchange_nothing(algo):
    team = make(algo).learn(32)
    assert team.consensus.communicator.messages_sent == 0
    assert all(m.consensus_vector() is None for m in team.models.values())


@pytest.mark.parametrize("algo", [QCentral, QDecentral, VCentral, VDecentral])
def test_critic_input_obs_is_refused_where_critics_must_agree(algo):
    with pytest.raises(ValueError, match="critic_input='obs' cannot work"):
        make(algo, critic_input="obs")
