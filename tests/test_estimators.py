"""Reward estimators: the pooled architecture, the replay fit, and what consensus buys."""

import warnings

import networkx as nx
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco
from sb3_deco.common.estimation.networks import AgentPooledEstimator, RewardEstimator, fit_regression
from tests.conftest import TinyTeamEnv


def test_pooled_estimator_is_invariant_to_agent_order():
    th.manual_seed(0)
    est = AgentPooledEstimator(n_agents=3, state_block=4, action_block=2)
    states, actions = th.randn(10, 3, 4), th.randn(10, 3, 2)
    perm = th.tensor([2, 0, 1])
    x = th.cat([states.reshape(10, -1), actions.reshape(10, -1)], 1)
    xp = th.cat([states[:, perm].reshape(10, -1), actions[:, perm].reshape(10, -1)], 1)
    th.testing.assert_close(est(x), est(xp))
    assert est(x).shape == (10,)


def test_fit_regression_learns_a_linear_target():
    th.manual_seed(0)
    x = th.randn(512, 3)
    y = x @ th.tensor([1.0, -2.0, 0.5]) + 0.3
    model = RewardEstimator(3, net_arch=[])
    opt = th.optim.SGD(model.parameters(), lr=0.1)
    fit_regression(model, opt, x, y, n_samples=512 * 50, batch_size=64)
    with th.no_grad():
        assert th.mean((model(x) - y) ** 2) < 1e-4


def test_parameters_vector_round_trip():
    est = RewardEstimator(5)
    vec = est.parameters_vector()
    est.load_parameters_vector(th.zeros_like(vec))
    assert float(est.parameters_vector().abs().sum()) == 0.0
    est.load_parameters_vector(vec)
    assert th.equal(est.parameters_vector(), vec)


class NoiseRewardEnv(TinyTeamEnv):
    """Each reward drawn afresh every step, a function of nothing the agents see or do."""

    def step(self, actions: dict):
        obs, rewards, terms, truncs, infos = super().step(actions)
        return obs, {a: float(self._rng.normal()) for a in rewards}, terms, truncs, infos


def _estimator_team(rounds: int, fit_blocks: int = 1, env: type = TinyTeamEnv, **estimator_kwargs) -> DecoTeam:
    return DecoTeam(
        QDeco,
        lambda: env(n_agents=3, length=10, linear_reward=True),
        nx.path_graph(3),
        n_envs=4,
        seed=0,
        n_steps=16,
        n_epochs=1,
        learning_rate=0.0,
        critic_learning_rate=0.0,
        estimator_learning_rate=0.1,
        estimator_epochs=8,
        estimator_batch_size=64,
        estimator_kwargs={"net_arch": [], **estimator_kwargs},
        consensus={"rounds": rounds, "fit_blocks": fit_blocks},
    )


@pytest.mark.parametrize("rounds,fit_blocks", [(20, 1), (20, 10)])
def test_consensus_makes_every_estimator_predict_the_team_reward(rounds, fit_blocks):
    # Linear estimators on shared inputs: the network average of the agents' fits is the fit of the team reward.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with_consensus = _estimator_team(rounds, fit_blocks).learn(64 * 30)
    r2_with = with_consensus.estimator_r2(n_steps=400, seed=1)
    assert min(r2_with.values()) > 0.95, r2_with
    assert not [w for w in caught if "reward estimators" in str(w.message)]


def test_a_team_whose_estimators_explain_nothing_says_so_once():
    team = _estimator_team(20, env=NoiseRewardEnv)
    with pytest.warns(UserWarning, match="explained less than 10% of the team reward's variance") as caught:
        team.learn(64 * 25)
        team.learn(64 * 25, reset_num_timesteps=False)
    assert len([w for w in caught if "reward estimators" in str(w.message)]) == 1


def test_without_consensus_each_estimator_learns_only_its_own_reward():
    # The same team as above with no mixing: each fit of an own reward is a poor predictor of the team's.
    with pytest.warns(UserWarning, match="reward estimators"):  # and the team says so while it trains
        without = _estimator_team(0).learn(64 * 30)
    r2_without = without.estimator_r2(n_steps=400, seed=1)
    assert max(r2_without.values()) < 0.5, r2_without


def test_pooled_estimator_needs_interchangeable_agents():
    with pytest.raises(ValueError, match="interchangeable agents"):
        DecoTeam(
            QDeco,
            lambda: TinyTeamEnv(n_agents=3, heterogeneous=True),
            nx.path_graph(3),
            n_steps=8,
            estimator_kwargs={"architecture": "pooled"},
        )
    with pytest.raises(ValueError, match="estimator architecture"):
        _estimator_team(1, architecture="transformer")
