"""The comparison algorithms: what each one trains on and what crosses an edge."""

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QCentral, QDecentral, QDeco, QIndependent, VCentral, VDecentral, VIndependent
from sb3_deco.common.agent.losses import counterfactual_advantage
from tests.conftest import TinyTeamEnv

SMALL = dict(n_steps=8, batch_size=16, n_epochs=2, estimator_batch_size=16, estimator_epochs=2)


def make(algo, **kwargs):
    return DecoTeam(algo, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=2, seed=0, **{**SMALL, **kwargs})


def test_q_central_shares_one_critic_trained_on_the_team_reward():
    team = make(QCentral).learn(48)
    # One canonical [s, a] layout, so one critic serves every agent; agent 0 trains it.
    assert len({id(m.policy.critic) for m in team.models.values()}) == 1
    assert [m.trains_critic for m in team.models.values()] == [True, False, False]
    model = team.models["agent_1"]
    np.testing.assert_array_equal(model._training_rewards(), model.rollout_buffer.team_rewards)
    # r̄ is the mean of the agents' private rewards.
    private = np.mean([m.rollout_buffer.private_rewards for m in team.models.values()], axis=0)
    np.testing.assert_allclose(model.rollout_buffer.team_rewards, private, atol=1e-6)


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
    team = make(QCentral, n_epochs=0, q_advantage="critic").learn(16)
    model = team.models["agent_1"]
    buf = model.rollout_buffer
    states, joint = buf.flat("states"), buf.flat("joint_actions")
    assert model.policy.critic_input_dim == states.shape[1] + joint.shape[1]
    # agent_1's own block is columns 2:4 of the one-hot joint action: substitute each own action b there.
    q = np.zeros((len(states), 2), dtype=np.float32)
    with th.no_grad():
        for b in range(2):
            with_b = joint.copy()
            with_b[:, 2:4] = np.eye(2)[b]
            q[:, b] = model.policy.critic_values(th.as_tensor(np.concatenate([states, with_b], axis=1)))[:, 0]
        probs = model.policy.action_probabilities(th.as_tensor(buf.flat("observations")))
    actions = th.as_tensor(buf.flat("actions").reshape(-1))
    expected = counterfactual_advantage(th.as_tensor(q), probs, actions)
    np.testing.assert_allclose(buf.advantages.reshape(-1), expected, atol=1e-6)


@pytest.mark.parametrize("algo", [QDecentral, VDecentral])
def test_decentral_variants_mix_critics_and_keep_mu_local(algo):
    team = make(algo, objective="average", consensus={"rounds": 60}).learn(64)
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


def _team_q(team, states, joint):
    """Every agent's Q(s, a) of the same (s, a), each read through its own critic path."""
    out = {}
    for agent, model in team.models.items():
        obs = np.zeros((len(states), 2), dtype=np.float32)  # the policy's input; Q(s, a) does not depend on it
        taken, _ = model._q_and_baseline(states, obs, joint, th.zeros(len(states)))
        out[agent] = taken.numpy()
    return out


@pytest.mark.parametrize("algo", [QDecentral, QCentral])
def test_joint_critics_holding_the_same_function_still_do_after_mixing(algo):
    team = make(algo, consensus={"rounds": 1}).learn(32)
    models = list(team.models.values())
    buf = models[0].rollout_buffer
    states, joint = buf.states.reshape(-1, buf.state_dim), buf.joint_actions.reshape(-1, buf.joint_action_dim)
    if algo is QDecentral:
        critics = [th.nn.utils.parameters_to_vector(m.policy.critic.parameters()).detach() for m in models]
        assert max(float((c - critics[0]).abs().max()) for c in critics) > 1e-3, "trained apart: a real test"
        # Give every agent agent_0's critic function, then run one round of the team's own mixing.
        for m in models[1:]:
            m.policy.critic.load_state_dict(models[0].policy.critic.state_dict())
        before = _team_q(team, states, joint)
        vectors = {a: m.consensus_vector() for a, m in team.models.items()}
        for agent, vector in team.consensus.mix(vectors, rounds=1).items():
            team.models[agent].load_consensus_vector(vector)
    else:
        assert len({id(m.policy.critic) for m in models}) == 1
        before = _team_q(team, states, joint)
    after = _team_q(team, states, joint)
    for agent in team.agents:
        np.testing.assert_allclose(after[agent], before["agent_0"], atol=1e-6)
    assert np.std(after["agent_0"]) > 1e-4


@pytest.mark.parametrize("algo", [QDecentral, VDecentral])
def test_mixed_critics_start_from_one_shared_initialisation(algo):
    team = make(algo)
    critics = [th.nn.utils.parameters_to_vector(m.policy.critic.parameters()) for m in team.models.values()]
    assert all(th.equal(c, critics[0]) for c in critics)
    actors = [th.nn.utils.parameters_to_vector(m.policy.actor_parameters()) for m in team.models.values()]
    assert not th.equal(actors[0], actors[1]), "actors still start apart (seed + i)"


@pytest.mark.parametrize("algo", [QCentral, VCentral])
def test_central_trains_on_the_mean_of_the_private_rewards_in_nearest_mode(algo):
    from sb3_deco_envs import spread

    team = DecoTeam(
        algo, lambda: spread.parallel_env(N=3, reward_mode="nearest"), nx.cycle_graph(3), n_envs=2, seed=0, **SMALL
    )
    team.learn(16)
    private = np.stack([m.rollout_buffer.private_rewards for m in team.models.values()])
    for model in team.models.values():
        np.testing.assert_allclose(model._training_rewards(), private.mean(axis=0), atol=1e-6)
    # In "nearest" mode r̄ is not mpe2's coverage score, so the test tells the two apart.
    env = spread.parallel_env(N=3, reward_mode="nearest")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(10):
        _, rewards, _, _, infos = env.step({a: int(rng.integers(5)) for a in env.agents})
        gaps.append(abs(np.mean(list(rewards.values())) - infos["agent_0"]["team_reward"]))
    assert max(gaps) > 0.05


@pytest.mark.parametrize("algo", [QCentral, QDecentral, QDeco, QIndependent])
def test_q_variants_default_to_the_return_advantage(algo):
    # Under q_advantage="auto" every Q critic (joint ones, and the truncated one with one output per Discrete
    # action) uses its TD(λ) target for Q(s, a^i); the baseline stays the counterfactual one.
    team = make(algo, n_epochs=0).learn(16)
    model = team.models["agent_1"]
    buf = model.rollout_buffer
    _, baseline = model._q_and_baseline(
        buf.flat("states"), buf.flat("observations"), buf.flat("joint_actions"), th.as_tensor(buf.flat("actions"))
    )
    np.testing.assert_allclose(buf.advantages.reshape(-1), buf.returns.reshape(-1) - baseline.numpy(), atol=1e-5)


def test_v_independent_with_an_observation_critic_is_ippo_and_trains():
    # critic_input="obs": each critic reads the agent's own observation (IPPO proper), not the global state.
    team = make(VIndependent, critic_input="obs")
    state_dim = team.joint_env.state_dim
    before = {
        a: th.nn.utils.parameters_to_vector(m.policy.parameters()).detach().clone() for a, m in team.models.items()
    }
    team.learn(32)
    for agent, model in team.models.items():
        obs_dim = int(np.prod(model.observation_space.shape))
        assert model.policy.critic_input_dim == obs_dim < state_dim
        after = th.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
        assert th.isfinite(after).all() and not th.equal(after, before[agent])
    # The values the learner bootstraps from depend on the observations alone, whatever the global state.
    model = team.models["agent_1"]
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(6, *model.observation_space.shape)).astype(np.float32)
    with th.no_grad():
        expected = model.policy.critic_values(th.as_tensor(obs.reshape(6, -1)))[:, 0].numpy()
    for states in (np.zeros((6, state_dim), np.float32), rng.normal(size=(6, state_dim)).astype(np.float32)):
        np.testing.assert_array_equal(model._values(states, obs), expected)
    # The default critic reads the global state.
    assert make(VIndependent).models["agent_1"].policy.critic_input_dim == state_dim
