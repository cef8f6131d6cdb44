"""The reward estimators' local fits stacked over alike agents: equal to agent-by-agent fits to rounding."""

from __future__ import annotations

import copy
import dataclasses
import functools

import networkx as nx
import pytest
import torch as th
from torch.testing import assert_close

from sb3_deco import VDeco, VIndependent
from sb3_deco.common.estimation.networks import AgentPooledEstimator, RewardEstimator, fit_regression
from sb3_deco.common.team.fits import fit_obstacle, fit_regression_stacked, truncated_fit_obstacle
from tests import conftest
from tests.conftest import SPREAD_3

#: As for the stacked actor-critic update: a batched product may round otherwise than ``F.linear``.
TOLERANCE = dict(rtol=1e-5, atol=3e-6)
N_AGENTS, N_ROWS, INPUT_DIM = 3, 200, 9


def estimators(net_arch: list[int] | str, optimizer_kwargs: dict) -> tuple[list[RewardEstimator], list]:
    """Each agent's estimator, from different starting points so that a mix-up of agents shows; ``"pooled"``: the
    agent-pooled estimator over 3 blocks of 2 state and 1 action entries (9 inputs), with hidden sizes 16, 16."""
    models: list[RewardEstimator] = []
    for seed in range(N_AGENTS):
        th.manual_seed(seed)
        if net_arch == "pooled":
            models.append(AgentPooledEstimator(3, 2, 1, [16, 16]))
        else:
            models.append(RewardEstimator(INPUT_DIM, net_arch))
    return models, [th.optim.SGD(m.parameters(), **optimizer_kwargs) for m in models]


@pytest.mark.parametrize(
    "net_arch, optimizer_kwargs, max_grad_norm, normalized, n_samples",
    [
        ([16, 16], {"lr": 0.05}, None, False, 4 * N_ROWS),
        ([16, 16], {"lr": 0.05}, 0.1, False, 4 * N_ROWS),  # the clip binds (checked below)
        ([16], {"lr": 0.05, "momentum": 0.9}, 1.0, False, 3 * N_ROWS + 50),  # momentum; a short last batch
        ([], {"lr": 0.5}, None, True, 2 * N_ROWS),  # normalised LMS on a linear model
        ("pooled", {"lr": 0.05}, 1.0, False, 4 * N_ROWS),  # encoder, max and mean pooling, head
    ],
)
def test_the_stacked_fit_equals_each_agents_own_fit(net_arch, optimizer_kwargs, max_grad_norm, normalized, n_samples):
    g = th.Generator().manual_seed(0)
    inputs = [th.randn(N_ROWS, INPUT_DIM, generator=g) for _ in range(N_AGENTS)]
    targets = [x[:, 0] * (i + 1) - x[:, 1] ** 2 for i, x in enumerate(inputs)]
    ours, our_optimizers = estimators(net_arch, optimizer_kwargs)
    theirs = copy.deepcopy(ours)
    their_optimizers = [th.optim.SGD(m.parameters(), **optimizer_kwargs) for m in theirs]
    for _ in range(2):  # the second fit starts from the momentum buffers the first one wrote back
        th.manual_seed(7)
        losses = fit_regression_stacked(
            ours, our_optimizers, inputs, targets, n_samples, 64, max_grad_norm, normalized=normalized
        )
        ours_rng = th.get_rng_state()
        th.manual_seed(7)
        expected = [
            fit_regression(m, o, x, y, n_samples, 64, max_grad_norm, normalized=normalized)
            for m, o, x, y in zip(theirs, their_optimizers, inputs, targets, strict=True)
        ]
        assert th.equal(ours_rng, th.get_rng_state())  # the same draws, in the same order
        assert_close(losses, expected, **TOLERANCE)
    for a, b, oa, ob in zip(ours, theirs, our_optimizers, their_optimizers, strict=True):
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            assert_close(p, q, **TOLERANCE)
            assert_close(oa.state.get(p, {}), ob.state.get(q, {}), **TOLERANCE)
    if max_grad_norm == 0.1:
        unclipped, unclipped_optimizers = estimators(net_arch, optimizer_kwargs)
        th.manual_seed(7)
        fit_regression_stacked(unclipped, unclipped_optimizers, inputs, targets, n_samples, 64)
        pairs = zip(unclipped[0].parameters(), ours[0].parameters(), strict=True)
        gap = max((p - q).abs().max().item() for p, q in pairs)
        assert gap > 1e3 * TOLERANCE["atol"]


make_team = functools.partial(conftest.make_team, env=SPREAD_3, graph=nx.cycle_graph(3), n_envs=2, n_steps=16, seed=0)


class OwnEstimator(RewardEstimator):
    pass


class OwnRolloutEnd(VDeco):
    def finish_rollout(self) -> None:
        super().finish_rollout()


def test_fits_that_do_not_qualify_say_why():
    assert fit_obstacle(list(make_team().models.values())) is None
    assert fit_obstacle(list(make_team(estimator_kwargs={"architecture": "pooled"}).models.values())) is None
    other = make_team()
    model = other.models[other.agents[1]]
    model.estimator.network = OwnEstimator(model.reward_estimator.input_dim)
    assert fit_obstacle(list(other.models.values())) == "the OwnEstimator estimator (stacked fits need MLPs)"
    streams = make_team(config={"rng_streams": "agent"})
    assert fit_obstacle(list(streams.models.values())) == "each agent draws from its own random streams"
    assert truncated_fit_obstacle(list(make_team(VDeco).models.values())) is None
    independent = list(make_team(VIndependent).models.values())
    assert truncated_fit_obstacle(independent) == "learners without a truncated reward estimator"
    assert fit_obstacle(independent) == "learners without a reward estimator"  # private rewards only
    own = list(make_team(OwnRolloutEnd).models.values())
    assert truncated_fit_obstacle(own) == "OwnRolloutEnd has its own finish_rollout()"
    team = make_team()
    estimator = team.models[team.agents[2]].estimator
    estimator.config = dataclasses.replace(estimator.config, batch_size=32)
    assert fit_obstacle(list(team.models.values())) == "different estimator batch_size"
    start = [m.reward_estimator.parameters_vector() for m in team.models.values()]
    team.learn(32)  # and fits agent by agent
    after = [m.reward_estimator.parameters_vector() for m in team.models.values()]
    assert not any(th.equal(a, b) for a, b in zip(after, start, strict=True))
