"""The two-headed action-value critics (decomposed, compatible) and critic-only epochs: their forms, their start,
and teams that train, save and load with them."""

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.baselines import QCentral
from sb3_deco.common.agent.critics import CompatibleQCritic, DecomposedQCritic
from sb3_deco.common.agent.policies import DecoPolicy
from sb3_deco_envs.credit_bed import CreditBed


def _randomise(module: nn.Module, seed: int) -> None:
    generator = th.Generator().manual_seed(seed)
    with th.no_grad():
        for p in module.parameters():
            p.copy_(th.randn(p.shape, generator=generator))


def _policy(action_space: spaces.Space, critic_input_dim: int, critic_output_dim: int, action_dim: int) -> DecoPolicy:
    return DecoPolicy(
        spaces.Box(-1, 1, (3,)),
        action_space,
        lambda _: 1e-3,
        critic_input_dim=critic_input_dim,
        critic_output_dim=critic_output_dim,
        critic_architecture="decomposed",
        critic_action_dim=action_dim,
    )


def test_box_critic_starts_flat_and_is_the_value_at_the_box_centre():
    box = spaces.Box(np.array([0.0, -2.0], np.float32), np.array([1.0, 4.0], np.float32))
    critic = _policy(box, 5, 1, 2).critic
    assert isinstance(critic, DecomposedQCritic)
    np.testing.assert_array_equal(critic.reference_action.numpy(), [0.5, 1.0])
    x = th.randn(6, 3)
    values = critic.value(x)
    for a in (th.zeros(6, 2), th.rand(6, 2) * th.tensor([1.0, 6.0]) - th.tensor([0.0, 2.0])):
        # The advantage head's last layer is zero: Q is V, whatever the action.
        th.testing.assert_close(critic(th.cat([x, a], dim=1)), values, rtol=0, atol=0)
    # With any weights, Q at the centre is V (A − A(a₀) vanishes there; (V + A) − A rounds in float32), and
    # elsewhere V + A − A(a₀).
    _randomise(critic, 0)
    centre = critic.reference_action.expand(6, -1)
    th.testing.assert_close(critic(th.cat([x, centre], dim=1)), critic.value(x), rtol=1e-6, atol=1e-6)
    a = th.rand(6, 2)
    want = critic.value(x) + critic.advantage(th.cat([x, a], 1)) - critic.advantage(th.cat([x, centre], 1))
    th.testing.assert_close(critic(th.cat([x, a], dim=1)), want, rtol=1e-6, atol=1e-6)


def test_discrete_critic_is_the_dueling_form_and_keeps_eq5_advantages():
    critic = _policy(spaces.Discrete(4), 3, 4, 0).critic
    x = th.randn(5, 3)
    th.testing.assert_close(critic(x), critic.value(x).expand(-1, 4), rtol=0, atol=0)
    _randomise(critic, 1)
    q, adv = critic(x), critic.advantage(x)
    th.testing.assert_close(q.mean(dim=1, keepdim=True), critic.value(x), rtol=1e-5, atol=1e-5)
    # Eq. 5's advantage under any policy is the advantage head's, centred the same way.
    probs = th.softmax(th.randn(5, 4), dim=1)
    eq5_q = q - (probs * q).sum(1, keepdim=True)
    eq5_a = adv - (probs * adv).sum(1, keepdim=True)
    th.testing.assert_close(eq5_q, eq5_a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "action_type, architecture", [("discrete", "decomposed"), ("box", "decomposed"), ("box", "compatible")]
)
def test_a_team_with_two_headed_critics_trains_saves_and_loads(tmp_path, action_type, architecture):
    env = CreditBed(n_agents=3, action_type=action_type, seed=0)
    kwargs = dict(n_steps=16, batch_size=32, q_advantage="critic", policy_kwargs={"critic_architecture": architecture})
    team = DecoTeam(QDeco, env, nx.cycle_graph(3), n_envs=2, seed=0, **kwargs)
    team.learn(96)
    model = team.models[team.agents[0]]
    assert isinstance(model.policy.critic, DecomposedQCritic if architecture == "decomposed" else CompatibleQCritic)
    assert model.policy.critic_action_dim == (1 if action_type == "box" else 0)
    head = model.policy.critic.advantage[-1]
    assert head.weight.abs().sum() > 0  # the advantage head has learned from its zero start
    team.save(tmp_path / "team")
    for safe in (False, True):
        loaded = DecoTeam.load(tmp_path / "team", env=env, safe=safe).models[team.agents[0]]
        for p, q in zip(model.policy.critic.parameters(), loaded.policy.critic.parameters(), strict=True):
            assert th.equal(p, q)
        assert loaded.policy.critic_architecture == architecture


def test_compatible_critic_reads_the_standardised_noise_and_its_baseline_is_the_value():
    """Eq. 5's advantage is ``h(x) · (u − m(o)) / σ(o)``, with ``m, σ`` read off the actor's layers here, and the
    counterfactual baseline is ``V(x)``: the Monte-Carlo mean of ``Q`` over the policy's own actions agrees."""
    env = CreditBed(n_agents=2, action_type="box", n_states=3, seed=1)
    kwargs = dict(n_steps=8, q_advantage="critic", policy_kwargs={"critic_architecture": "compatible"})
    team = DecoTeam(QDeco, env, nx.path_graph(2), n_envs=2, seed=0, **kwargs)
    model = team.models[team.agents[0]]
    policy = model.policy
    _randomise(policy.critic, 2)
    obs = np.arange(6) % 3
    states = np.zeros((6, model.state_dim), dtype=np.float32)
    states[np.arange(6), obs] = 1.0  # any global states will do
    actions = th.randn(6, 1) * 2
    taken, baseline = model._q_and_baseline(states, obs, None, actions)
    with th.no_grad():
        features = policy.extract_features(model._tensor(obs), policy.features_extractor)
        mean, std = policy.action_net(policy.actor_net(features)), policy.log_std.exp()
        x = th.as_tensor(states)
        want = policy.critic.advantage(x) * (actions - mean) / std
        th.testing.assert_close(taken - baseline, want.sum(dim=1), rtol=1e-5, atol=1e-5)
        th.testing.assert_close(baseline, policy.critic.value(x).squeeze(1), rtol=0, atol=0)
        n = 4000
        many = model._tensor(np.tile(obs, n))
        sample = policy.get_distribution(many).sample()
        draws = model.q_values(x.repeat(n, 1), sample, policy.standardised_actions(many, sample)).reshape(n, 6)
        scale = policy.critic.advantage(x).abs().squeeze(1)
    assert th.all((draws.mean(dim=0) - baseline).abs() < 5 * scale / np.sqrt(n))


@pytest.mark.parametrize("action_type, distribution", [("discrete", None), ("box", "beta")])
def test_compatible_critic_needs_gaussian_box_actions(action_type, distribution):
    env = CreditBed(n_agents=2, action_type=action_type, seed=0)
    policy_kwargs = {"critic_architecture": "compatible", "action_distribution": distribution}
    if distribution is None:
        del policy_kwargs["action_distribution"]
    with pytest.raises(ValueError, match="'compatible' needs a Q critic"):
        DecoTeam(QDeco, env, nx.path_graph(2), n_envs=1, policy_kwargs=policy_kwargs)


@pytest.mark.parametrize("algo", [VDeco, QCentral])
def test_decomposed_critic_needs_an_own_action_q_critic(algo):
    env = CreditBed(n_agents=2, seed=0)
    with pytest.raises(ValueError, match="needs a critic on the agent's own action"):
        DecoTeam(algo, env, nx.path_graph(2), n_envs=1, policy_kwargs={"critic_architecture": "decomposed"})


def test_unknown_critic_architecture_is_refused():
    with pytest.raises(ValueError, match="critic_architecture must be one of"):
        DecoPolicy(spaces.Box(-1, 1, (3,)), spaces.Discrete(2), lambda _: 1e-3, critic_architecture="dueling")


def _bed_team(critic_epochs: int, **kwargs) -> DecoTeam:
    env = CreditBed(n_agents=3, action_type="box", horizon=4, seed=0)
    return DecoTeam(QDeco, env, nx.cycle_graph(3), n_envs=2, seed=3, n_steps=16, batch_size=16,
                    critic_epochs=critic_epochs, **kwargs)  # fmt: skip


def _rollout_critic_loss(model: QDeco) -> float:
    buf = model.rollout_buffer
    with th.no_grad():
        batch = next(buf.get(buf.buffer_size * buf.n_envs))
        values = model.q_values(model._critic_batch_input(batch), batch.actions)
        return float(((values - batch.returns) ** 2).mean())


def test_critic_only_epochs_change_only_the_critic_and_fit_it_closer():
    """One rollout and update each: the actor (and its optimiser moments) as without the extra epochs, bit for
    bit, since the actor's step comes first and gets no gradient after; the critic nearer the rollout's targets."""
    # Both act and update agent by agent on each agent's own random streams: the extra epochs' shuffles then
    # cannot reorder a later agent's minibatches.
    plain, more = (_bed_team(k, config={"stack_agents": False, "rng_streams": "agent"}).learn(32) for k in (0, 20))
    for agent in plain.agents:
        a, b = plain.models[agent].policy, more.models[agent].policy
        for p, q in zip(a.actor_parameters(), b.actor_parameters(), strict=True):
            assert th.equal(p, q)
            assert th.equal(a.optimizer.state[p]["exp_avg"], b.optimizer.state[q]["exp_avg"])
        assert not all(th.equal(p, q) for p, q in zip(a.critic.parameters(), b.critic.parameters(), strict=True))
        assert _rollout_critic_loss(more.models[agent]) < 0.8 * _rollout_critic_loss(plain.models[agent])
    assert _bed_team(2).learn(32).loop.stacking_obstacle == "critic-only epochs (critic_epochs > 0)"


def test_critic_epochs_must_be_a_non_negative_integer():
    with pytest.raises(ValueError, match="critic_epochs must be an integer >= 0"):
        _bed_team(-1)
