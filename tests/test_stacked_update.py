"""Alike agents stacked: one batched pass for acting and one update for all, equal to agent by agent to rounding."""

from __future__ import annotations

import networkx as nx
import pytest
import torch as th
import torch.nn.functional as F
from torch.testing import assert_close

import sb3_deco.common.team.fits as stacked_estimation
import sb3_deco.common.team.loop as loop_module
from sb3_deco import DecoTeam, QCentral, QDecentral, QDeco, VDeco
from sb3_deco.common.agent.policies import DecoPolicy
from sb3_deco.common.agent.stacked_update import StackedActors, _linear, stacking_obstacle
from tests import conftest
from tests.conftest import SPREAD_3

SETTINGS = dict(n_envs=4, seed=3, n_steps=32, n_epochs=2, batch_size=48)  # 128 samples: minibatches 48, 48, 32
AGENT_BY_AGENT = {"stack_agents": False}
AGENT_STREAMS = {"rng_streams": "agent"}


def make_team(algo: type, continuous: bool = False, **kwargs) -> DecoTeam:
    graph, env_kwargs = nx.cycle_graph(3), {"continuous_actions": continuous}
    return conftest.make_team(algo, SPREAD_3, graph, env_kwargs, **SETTINGS, **kwargs)


#: A batched product and ``F.linear`` on separately allocated tensors may take different BLAS kernels (size,
#: alignment, CPU), so stacked and per-agent results agree to float32 rounding, not bit for bit. After two updates
#: the largest difference measured was 6e-8 on values up to 12 (AMD EPYC, torch 2.13.0); this bound leaves 50×.
TOLERANCE = dict(rtol=1e-5, atol=3e-6)


def state_of(team: DecoTeam) -> list[th.Tensor]:
    """Every agent's parameters, optimiser state and reward estimator, in a fixed order."""
    out: list[th.Tensor] = []
    for model in team.models.values():
        out += [p.detach() for p in model.policy.parameters()]
        if model.uses_reward_estimator:
            out += [p.detach() for p in model.reward_estimator.parameters()]
        if getattr(model, "uses_truncated_estimator", False):
            out += [p.detach() for p in model.truncated_estimator.parameters()]
        for group in model.policy.optimizer.param_groups:
            for p in group["params"]:
                out += [v for v in model.policy.optimizer.state[p].values()]
    return out


@pytest.fixture
def counted(monkeypatch):
    """Counts the stacked updates and stacked acting steps the team runs."""
    calls = {"train": 0, "act": 0, "fit": 0}
    train, act, fit = loop_module.train_stacked, StackedActors.act, stacked_estimation.fit_regression_stacked

    def counting_train(models):
        calls["train"] += 1
        return train(models)

    def counting_act(self, obs):
        calls["act"] += 1
        return act(self, obs)

    def counting_fit(*args, **kwargs):
        calls["fit"] += 1
        return fit(*args, **kwargs)

    monkeypatch.setattr(loop_module, "train_stacked", counting_train)
    monkeypatch.setattr(stacked_estimation, "fit_regression_stacked", counting_fit)
    monkeypatch.setattr(StackedActors, "act", counting_act)
    return calls


@pytest.mark.parametrize(
    "algo, kwargs, stacked_acting",
    [
        (QDeco, {}, True),
        (QDeco, {"estimator_kwargs": {"architecture": "pooled"}}, True),  # the agent-pooled estimator
        (QDecentral, {}, True),  # a critic on the joint action
        (VDeco, {}, True),  # V heads: one output
        (QDeco, {"clip_range": None, "normalize_advantage": False, "max_grad_norm": 0.05}, True),
        (QDeco, {"config": AGENT_STREAMS}, False),  # own streams: the update is stacked, acting is not
        # Box actions: the squashed Gaussian (its entropy draws noise), the Beta and the clipped Gaussian.
        (QDeco, {"continuous": True}, True),  # the Q critic reads the executed own action
        (VDeco, {"continuous": True}, True),
        (QDecentral, {"continuous": True, "config": AGENT_STREAMS}, False),
        (VDeco, {"continuous": True, "policy_kwargs": {"action_distribution": "beta"}}, True),
        (QDeco, {"continuous": True, "policy_kwargs": {"action_distribution": "clipped"}}, True),
    ],
)
def test_stacked_agents_equal_agent_by_agent_to_rounding(algo, kwargs, stacked_acting, counted):
    kwargs = dict(kwargs)
    streams = kwargs.pop("config", {})
    reference = make_team(algo, config=streams | AGENT_BY_AGENT, **kwargs)
    reference.learn(256)
    assert counted == {"train": 0, "act": 0, "fit": 0}
    team = make_team(algo, config=streams, **kwargs)
    team.learn(256)
    # Two rollouts: the second update starts from the optimiser state the first one wrote back.
    assert counted["train"] == 2
    # The estimators' fits (λ, and V-Deco's ζ) are stacked where each agent draws from the global stream.
    first = team.models[team.agents[0]]
    fits = first.uses_reward_estimator + getattr(first, "uses_truncated_estimator", False)
    assert counted["fit"] == (2 * fits if first.random_state is None else 0)
    assert counted["act"] == (64 if stacked_acting else 0)
    ours, theirs = state_of(team), state_of(reference)
    assert len(ours) == len(theirs) > 0
    for a, b in zip(ours, theirs, strict=True):
        assert_close(a, b, **TOLERANCE)
    for agent in team.agents:
        logged = {k: v for k, v in team.models[agent].logger.name_to_value.items() if k.startswith("train/")}
        expected = {k: v for k, v in reference.models[agent].logger.name_to_value.items() if k.startswith("train/")}
        assert logged.keys() == expected.keys() and "train/value_loss" in logged
        assert_close(logged, expected, **TOLERANCE)
    # The actions taken were the same (Discrete: equal; Box: the same noise through a rounding-close mean).
    for agent in team.agents:
        ours_buf, theirs_buf = team.models[agent].rollout_buffer, reference.models[agent].rollout_buffer
        assert_close(ours_buf.actions, theirs_buf.actions, **TOLERANCE)
        assert_close(ours_buf.rewards, theirs_buf.rewards, **TOLERANCE)


def test_a_mutated_stacked_update_is_caught(monkeypatch):
    """The equality above is not vacuous: the same comparison fails once the stacked clip is skipped."""
    import sb3_deco.common.agent.stacked_update as stacked

    reference = make_team(QDeco, config=AGENT_BY_AGENT, max_grad_norm=0.05)
    reference.learn(128)
    monkeypatch.setattr(stacked._StackedParameters, "clip_gradients", lambda self, max_norm: None)
    team = make_team(QDeco, max_grad_norm=0.05)
    team.learn(128)
    largest = max((a - b).abs().max().item() for a, b in zip(state_of(team), state_of(reference), strict=True))
    assert largest > 1e3 * TOLERANCE["atol"]


@pytest.mark.parametrize("offset", [0, 1, 3])
@pytest.mark.parametrize(
    "rows, n_in, n_out", [(1, 2, 1), (3, 18, 5), (7, 4, 64), (48, 18, 64), (256, 64, 1), (33, 65, 7)]
)
def test_the_batched_product_equals_f_linear_on_separate_tensors(rows, n_in, n_out, offset):
    """Odd sizes and storage offsets (views into one buffer, as stacked minibatches are) against F.linear on
    separately allocated copies, as each agent's own network computes it."""
    th.manual_seed(rows * n_in + offset)
    n = 4
    storage = th.randn(offset + n * rows * n_in)
    x = storage[offset:].view(n, rows, n_in)
    weight, bias = th.randn(n, n_out, n_in), th.randn(n, n_out)
    expected = th.stack([F.linear(x[i].clone(), weight[i].clone(), bias[i].clone()) for i in range(n)])
    assert_close(_linear(x, weight, bias), expected, **TOLERANCE)
    assert_close(_linear(x, weight, None), expected - bias.unsqueeze(1), **TOLERANCE)


class OwnDistributionPolicy(DecoPolicy):
    def get_distribution(self, obs):
        return super().get_distribution(obs)


def test_teams_that_do_not_qualify_say_why_and_train_agent_by_agent(counted, capsys):
    own = make_team(QDeco, verbose=1, policy=OwnDistributionPolicy)
    own.learn(128)
    assert "per-agent updates: OwnDistributionPolicy has its own get_distribution()" in capsys.readouterr().out
    assert counted == {"train": 0, "act": 0, "fit": 1}  # the estimators still qualify
    central = make_team(QCentral)
    central.learn(128)
    assert central.loop.stacking_obstacle.startswith("a shared critic")
    assert counted["train"] == 0
    # A setting changed on one agent is noticed, and that team falls back too.
    team = make_team(QDeco)
    team.models[team.agents[1]].ent_coef = 0.02
    assert stacking_obstacle(list(team.models.values())) == "different ent_coef"
    team.learn(128)
    assert counted["train"] == 0


def test_a_stacked_team_saves_and_loads(tmp_path):
    team = make_team(QDeco)
    team.learn(128)
    team.save(tmp_path / "team")
    loaded = DecoTeam.load(tmp_path / "team", SPREAD_3)
    assert loaded.stack_agents
    for a, b in zip(state_of(team), state_of(loaded), strict=True):
        assert th.equal(a, b)  # saved and read back, no arithmetic: exact
