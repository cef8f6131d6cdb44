"""The joint compatible critic of the Central and Decentral baselines: ``Q(s, z) = V(s) + Σ_j h_j(s) · z^j`` on
every agent's standardised action, its exact counterfactual baseline, and teams that train, save and load."""

import networkx as nx
import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_deco import DecoTeam
from sb3_deco.baselines import QCentral, QDecentral
from sb3_deco.common.agent.critics import CompatibleQCritic
from sb3_deco.common.team.builder import check_joint_compatible
from sb3_deco.common.team.distributed import NullPolicy
from sb3_deco.qdeco.qdeco import QDecoJointCritic
from sb3_deco_envs.credit_bed import CreditBed

COMPATIBLE = {"critic_architecture": "compatible"}


def _randomise(module: nn.Module, seed: int) -> None:
    generator = th.Generator().manual_seed(seed)
    with th.no_grad():
        for p in module.parameters():
            p.copy_(0.5 * th.randn(p.shape, generator=generator))


def _team(algo, **kwargs) -> DecoTeam:
    env = CreditBed(n_agents=3, action_type="box", n_states=3, seed=1)
    return DecoTeam(algo, env, nx.cycle_graph(3), n_envs=2, seed=0, n_steps=8, policy_kwargs=COMPATIBLE, **kwargs)


def _standardised(model, obs: np.ndarray, actions: np.ndarray) -> th.Tensor:
    """``(u − m(o)) / σ``, with the Gaussian's mean read off the actor's layers (not through the distribution)."""
    policy = model.policy
    with th.no_grad():
        features = policy.extract_features(model._tensor(obs), policy.features_extractor)
        mean = policy.action_net(policy.actor_net(features))
        return (model._tensor(actions) - mean) / policy.log_std.exp()


def test_the_team_hands_every_critic_each_agents_standardised_actions_and_eq5_is_the_own_term():
    """One rollout without an update (``n_epochs=0``): each buffer holds every agent's ``z`` in agent order, and
    agent i's Eq. 5 advantage is ``h_i(s) · z^i`` of the critic's own heads."""
    team = _team(QCentral, n_epochs=0, q_advantage="critic")
    models = list(team.models.values())
    critic = models[0].policy.critic
    assert isinstance(critic, CompatibleQCritic) and all(m.policy.critic is critic for m in models)
    assert all(m.joint_compatible_critic and m.policy.critic_action_dim == 3 for m in models)
    _randomise(critic, 0)
    team.learn(16)
    joint_z = th.cat(
        [_standardised(m, m.rollout_buffer.flat("observations"), m.rollout_buffer.flat("actions")) for m in models],
        dim=1,
    )
    with th.no_grad():
        states = models[0]._tensor(models[0].rollout_buffer.flat("states"))
        terms = critic.advantage(states) * joint_z
    for i, model in enumerate(models):
        buf = model.rollout_buffer
        th.testing.assert_close(model._tensor(buf.flat("critic_actions")), joint_z, rtol=1e-5, atol=1e-5)
        want = terms[:, i].numpy().reshape(buf.advantages.shape)
        np.testing.assert_allclose(buf.advantages, want, rtol=1e-4, atol=1e-5)
    assert np.abs(models[0].rollout_buffer.advantages).max() > 1e-2  # the randomised heads give real advantages


def test_the_baseline_is_the_mean_of_q_over_the_own_policy_and_ignores_the_own_action():
    team = _team(QCentral, n_epochs=0, q_advantage="critic")
    models = list(team.models.values())
    critic = models[0].policy.critic
    _randomise(critic, 1)
    team.learn(16)
    model = models[1]
    buf = model.rollout_buffer
    states, obs = buf.flat("states")[:6], buf.flat("observations")[:6]
    z = model._tensor(buf.flat("critic_actions")[:6])
    taken, baseline = model._q_and_baseline(states, obs, None, None, z)
    assert taken is not None
    # The own block replaced by anything: the same baseline; another agent's block replaced: another one.
    own_changed, other_changed = z.clone(), z.clone()
    own_changed[:, 1] = th.randn(6)
    other_changed[:, 2] += 1.0
    th.testing.assert_close(model._q_and_baseline(states, obs, None, None, own_changed)[1], baseline)
    assert not th.allclose(model._q_and_baseline(states, obs, None, None, other_changed)[1], baseline)
    # Σ_b π^i(b | o) Q(s, (b, a^{-i})) by Monte Carlo over the agent's own policy.
    n = 4000
    with th.no_grad():
        many_obs = model._tensor(np.tile(obs, (n, 1)))
        draws = model.policy.get_distribution(many_obs).sample()
        rows = z.repeat(n, 1)
        rows[:, 1] = model.policy.standardised_actions(many_obs, draws).squeeze(1)
        s = model._tensor(states).repeat(n, 1)
        q = critic(th.cat([s, rows], dim=1)).reshape(n, 6)
        scale = critic.advantage(model._tensor(states))[:, 1].abs()
    assert th.all((q.mean(dim=0) - baseline).abs() < 5 * scale / np.sqrt(n) + 1e-6)
    # Without actions: E_{a∼π} Q(s, a) = V(s), the critic's bootstrap.
    th.testing.assert_close(
        model._q_and_baseline(states, obs, None, None)[1], critic.value(model._tensor(states)).squeeze(1).detach()
    )


@pytest.mark.parametrize("algo", [QCentral, QDecentral, QDecoJointCritic])
def test_teams_with_a_joint_compatible_critic_train_save_and_load(tmp_path, algo):
    team = _team(algo, batch_size=16, q_advantage="critic")
    team.learn(64)
    model = team.models[team.agents[0]]
    assert isinstance(model.policy.critic, CompatibleQCritic)
    assert model.policy.critic.advantage[-1].weight.abs().sum() > 0  # learned from its zero start
    team.save(tmp_path / "team")
    loaded = DecoTeam.load(tmp_path / "team", env=CreditBed(n_agents=3, action_type="box", n_states=3, seed=1))
    other = loaded.models[team.agents[0]]
    assert other.joint_compatible_critic
    for p, q in zip(model.policy.critic.parameters(), other.policy.critic.parameters(), strict=True):
        assert th.equal(p, q)
    loaded.learn(16)  # and goes on training


def test_a_joint_compatible_critic_is_refused_beside_fixed_policies_and_across_processes():
    env = CreditBed(n_agents=3, action_type="box", seed=0)
    fixed = {"agent_2": NullPolicy(env.action_space("agent_2"))}
    with pytest.raises(ValueError, match="fixed policies have none"):
        DecoTeam(QCentral, env, nx.path_graph(2), n_envs=1, fixed_policies=fixed, policy_kwargs=COMPATIBLE)
    team = _team(QDecentral)
    models = dict(team.models)
    with pytest.raises(ValueError, match="split over processes"):
        check_joint_compatible(team.joint_env, team.agents, team.agents[:1], {a: models[a] for a in team.agents[:1]})


def test_a_joint_compatible_critic_needs_gaussian_box_actions():
    env = CreditBed(n_agents=2, action_type="discrete", seed=0)
    with pytest.raises(ValueError, match="'compatible' needs a Q critic"):
        DecoTeam(QDecentral, env, nx.path_graph(2), n_envs=1, policy_kwargs=COMPATIBLE)
