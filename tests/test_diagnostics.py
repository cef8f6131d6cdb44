"""The one-step counterfactual score of a reward estimate in each agent's own direction, and the env copies it needs."""

from __future__ import annotations

import copy
import functools

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco, QIndependent
from sb3_deco.common.team.callback import TeamCallback
from sb3_deco.common.team.diagnostics import OwnDirectionCallback, own_direction_r2
from sb3_deco_envs.cacc import CACCEnv
from sb3_deco_envs.credit_bed import CreditBed

N, S, A = 3, 3, 4


def make_bed(**kwargs) -> CreditBed:
    return CreditBed(n_agents=N, n_states=S, n_actions=A, coupling="neighbour", horizon=4, noise=0.3, seed=2, **kwargs)


def test_a_copy_of_the_credit_bed_steps_on_as_the_bed_would_and_apart_from_it():
    env = make_bed()
    env.reset(seed=5)
    env.step(dict.fromkeys(env.agents, 1))
    twin = copy.deepcopy(env)
    actions = {a: i % A for i, a in enumerate(env.agents)}
    obs_twin, rew_twin, *_ = twin.step(actions)
    obs, rew, *_ = env.step(actions)
    assert rew_twin == rew and obs_twin == obs  # the same noise draw too: the generator was copied
    twin.step(actions)
    assert env._t == 2 and twin._t == 3


def test_a_copy_of_the_cacc_platoon_steps_on_as_the_platoon_would():
    env = CACCEnv()
    env.reset(seed=1)
    twin = copy.deepcopy(env)
    actions = {a: env.action_space(a).sample() for a in env.agents}
    np.testing.assert_array_equal(twin.step(actions)[0][env.agents[0]], env.step(actions)[0][env.agents[0]])


@functools.cache
def bed_team() -> DecoTeam:
    return DecoTeam(QDeco, make_bed, nx.cycle_graph(N), seed=0, n_steps=16, batch_size=16, n_epochs=1)


def true_team_reward(states: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """r̄ without its noise, from the one-hot global states and joint actions as the estimators read them"""
    bed = make_bed()
    local = states.reshape(-1, N, S).argmax(axis=2)
    actions = joint.reshape(-1, N, A).argmax(axis=2)
    return np.array([bed.rewards(s, a).mean() for s, a in zip(local, actions, strict=True)])


@pytest.mark.parametrize(
    ("estimate", "expected"),
    [
        (true_team_reward, 1.0),  # the effect exactly: the noise is one draw for every probe of a state
        (lambda s, a: np.full(len(s), 7.0), 0.0),  # no effect
        (lambda s, a: -true_team_reward(s, a), -3.0),  # the effect reversed: 1 - (2d)² / d²
    ],
)
def test_the_score_is_one_for_the_true_effect_zero_for_none_and_minus_three_for_its_reverse(
    estimate, expected, monkeypatch
):
    team = bed_team()
    for model in team.models.values():
        monkeypatch.setattr(model, "predict_team_reward", estimate)
    scores = own_direction_r2(team, n_steps=12, every=1, n_draws=4, seed=0)
    assert set(scores) == set(team.models)
    np.testing.assert_allclose(list(scores.values()), expected, atol=1e-9)


def test_an_untrained_estimate_scores_below_the_true_effect():
    scores = own_direction_r2(bed_team(), n_steps=12, every=1, n_draws=4, seed=0)
    assert all(np.isfinite(v) and v < 0.99 for v in scores.values())


class Rebuilt(CreditBed):
    """A bed copied as an ``EzPickle`` env without a ``__deepcopy__`` is: rebuilt from its constructor's arguments."""

    def __deepcopy__(self, memo):
        return type(self)(*self._ezpickle_args, **self._ezpickle_kwargs)


def test_an_env_whose_copy_is_not_in_its_state_is_refused_with_a_message():
    def make():
        return Rebuilt(n_agents=N, n_states=S, n_actions=A, horizon=4)

    team = DecoTeam(QDeco, make, nx.cycle_graph(N), seed=0, n_steps=16, batch_size=16, n_epochs=1)
    with pytest.raises(ValueError, match="deep copy of .* is not in the env's state.*__deepcopy__"):
        own_direction_r2(team, n_steps=2, every=1, n_draws=2)


def test_a_learner_without_an_estimator_and_bad_settings_are_refused():
    team = DecoTeam(QIndependent, make_bed, nx.cycle_graph(N), seed=0, n_steps=16, batch_size=16, n_epochs=1)
    with pytest.raises(ValueError, match="QIndependent has no reward estimator"):
        own_direction_r2(team)
    with pytest.raises(ValueError, match="n_draws >= 2"):
        own_direction_r2(bed_team(), n_draws=1)


class Logged(TeamCallback):
    """Reads what the callbacks before it logged at each update."""

    def __init__(self):
        super().__init__()
        self.values: list[tuple[float, float]] = []

    def _on_update(self) -> bool:
        logged = self.team.logger.name_to_value
        if "deco/own_direction_r2" in logged:
            self.values.append((logged["deco/own_direction_r2"], logged["deco/own_direction_r2_min"]))
        return True


def test_the_callback_logs_the_score_during_training_and_leaves_training_as_it_would_have_been():
    def train(callbacks):
        team = DecoTeam(QDeco, make_bed, nx.cycle_graph(N), seed=0, n_steps=16, batch_size=16, n_epochs=1)
        team.learn(64, callback=callbacks)
        return team

    measure, logged = OwnDirectionCallback(eval_freq=32, n_steps=8, every=2, n_draws=3), Logged()
    probed, plain = train([measure, logged]), train(None)
    assert measure.timesteps == [32, 64]
    assert [set(s) for s in measure.scores] == [set(probed.models)] * 2
    expected = [(np.median(list(s.values())), min(s.values())) for s in measure.scores]
    np.testing.assert_allclose(logged.values, expected, rtol=0, atol=0)
    for agent, model in plain.models.items():  # separately trained teams: the probes' draws were put back
        for a, b in zip(model.policy.parameters(), probed.models[agent].policy.parameters(), strict=True):
            assert th.equal(a, b)


def test_the_callback_refuses_a_learner_without_an_estimator_and_bad_settings():
    team = DecoTeam(QIndependent, make_bed, nx.cycle_graph(N), seed=0, n_steps=16, batch_size=16, n_epochs=1)
    with pytest.raises(ValueError, match="QIndependent has no reward estimator"):
        team.learn(16, callback=[OwnDirectionCallback(eval_freq=16)])
    with pytest.raises(ValueError, match="eval_freq"):
        OwnDirectionCallback(eval_freq=0)
    with pytest.raises(ValueError, match="n_draws >= 2"):
        OwnDirectionCallback(eval_freq=16, n_draws=1)
