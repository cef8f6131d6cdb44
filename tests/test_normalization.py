"""Stable at ordinary scales: clipped estimator steps by default, and opt-in running normalisation."""

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.common.agent.normalization import normalize_config
from tests.conftest import TinyTeamEnv

SMALL = dict(n_steps=16, batch_size=32, n_epochs=2, estimator_batch_size=32)


class ScaledEnv(TinyTeamEnv):
    """TinyTeamEnv with observations multiplied by ``obs_scale`` and rewards by ``reward_scale``."""

    def __init__(self, obs_scale: float = 50.0, reward_scale: float = 100.0, **kwargs):
        super().__init__(**kwargs)
        self.obs_scale, self.reward_scale = obs_scale, reward_scale

    def observation_space(self, agent):
        return spaces.Box(-10.0 * self.obs_scale, 10.0 * self.obs_scale, (2,), np.float32)

    def reset(self, seed=None, options=None):
        obs, infos = super().reset(seed=seed, options=options)
        return {a: o * self.obs_scale for a, o in obs.items()}, infos

    def step(self, actions):
        obs, rewards, terms, truncs, infos = super().step(actions)
        obs = {a: o * self.obs_scale for a, o in obs.items()}
        return obs, {a: r * self.reward_scale for a, r in rewards.items()}, terms, truncs, infos


def all_parameters(team):
    for model in team.models.values():
        yield from model.policy.parameters()
        yield from model.reward_estimator.parameters()
        yield from getattr(model, "truncated_estimator", th.nn.Linear(1, 1)).parameters()


@pytest.mark.parametrize("continuous", [False, True])
@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_observations_x50_and_rewards_x100_train_finite_under_the_defaults(algo, continuous):
    # Plain SGD at the default rate diverged here on the first rollout; the clipped step keeps it finite.
    team = DecoTeam(algo, lambda: ScaledEnv(continuous=continuous), nx.path_graph(3), n_envs=2, seed=0)
    team.learn(1024)
    assert all(bool(th.isfinite(p).all()) for p in all_parameters(team))
    states = team.models["agent_0"].rollout_buffer.flat("states")
    assert np.abs(states).max() > 50  # the scales really reached the networks


@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_normalize_makes_training_nearly_invariant_to_the_scales(algo):
    # Standardised inputs and rewards over one team-wide scale: x50 observations and x100 rewards train (up to the
    # normaliser's epsilon and initial statistics) like the unscaled env.
    teams = []
    for obs_scale, reward_scale in ((1.0, 1.0), (50.0, 100.0)):
        env = lambda o=obs_scale, r=reward_scale: ScaledEnv(o, r)  # noqa: E731
        team = DecoTeam(algo, env, nx.path_graph(3), n_envs=2, seed=0, normalize=True, **SMALL)
        teams.append(team.learn(320))
    scales = [t.models["agent_0"].normalizer.reward_scale for t in teams]
    assert scales[1] / scales[0] == pytest.approx(100.0, rel=0.01)
    diff = max(
        float((p - q).detach().abs().max())
        for a in teams[0].agents
        for p, q in zip(teams[0].models[a].policy.parameters(), teams[1].models[a].policy.parameters(), strict=True)
    )
    assert diff < 0.02


def test_normalize_shares_state_statistics_and_one_reward_scale():
    team = DecoTeam(QDeco, lambda: ScaledEnv(), nx.path_graph(3), n_envs=2, seed=0, normalize=True, **SMALL)
    team.learn(64)
    norms = [m.normalizer for m in team.models.values()]
    for n in norms[1:]:
        # Consensus mixes critics and λ that read the state: every agent must normalise it alike.
        np.testing.assert_array_equal(n.state_rms.mean, norms[0].state_rms.mean)
        np.testing.assert_array_equal(n.state_rms.var, norms[0].state_rms.var)
        assert n.reward_scale == norms[0].reward_scale
    # Own observations have their own statistics (agents sit at different places).
    assert not np.array_equal(norms[0].obs_rms.mean, norms[1].obs_rms.mean)
    # r̄ stays the mean of the private rewards in training units, so λ's consensus target is r̄ / scale.
    bufs = [m.rollout_buffer for m in team.models.values()]
    private = np.stack([b.flat("private_rewards") for b in bufs], axis=1)
    np.testing.assert_allclose(bufs[0].flat("team_rewards"), private.mean(axis=1), rtol=1e-5, atol=1e-6)
    assert np.abs(private).max() < 10  # ~100 per step in the env


def test_normalize_statistics_are_saved_and_used_by_predict(tmp_path):
    team = DecoTeam(VDeco, lambda: ScaledEnv(), nx.path_graph(3), n_envs=2, seed=0, normalize=True, **SMALL)
    team.learn(128)
    team.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), env=lambda: ScaledEnv())
    obs = np.array([[120.0, -300.0], [5.0, 40.0], [-450.0, 200.0]], dtype=np.float32)
    for agent in team.agents:
        model, again = team.models[agent], loaded.models[agent]
        np.testing.assert_array_equal(model.normalizer.obs_rms.mean, again.normalizer.obs_rms.mean)
        assert again.normalizer.reward_scale == model.normalizer.reward_scale
        actions = model.predict(obs, deterministic=True)[0]
        np.testing.assert_array_equal(actions, again.predict(obs, deterministic=True)[0])
        # predict reads the normalised observation: it is the policy's action there.
        by_hand = model.policy.predict(model.normalizer.obs(obs), deterministic=True)[0]
        np.testing.assert_array_equal(actions, by_hand)
    # The estimate of r̄ comes back in the env's units (rewards of order 100 per step).
    buf = team.models["agent_0"].rollout_buffer
    raw_states = buf.flat("states") * np.sqrt(team.models["agent_0"].normalizer.state_rms.var + 1e-8)
    raw_states += team.models["agent_0"].normalizer.state_rms.mean
    estimate = team.models["agent_0"].predict_team_reward(raw_states, buf.flat("joint_actions"))
    assert np.abs(estimate).mean() > 5


@pytest.mark.parametrize(
    ("normalize", "error", "match"),
    [
        ({"obs": True, "rewards": True}, ValueError, r"unknown normalize keys \['rewards'\]"),
        ({"clip_obs": 0.0}, ValueError, r"normalize\['clip_obs'\] must be positive"),
        ("yes", TypeError, r"normalize must be a bool or a dict"),
    ],
)
def test_bad_normalize_options_are_named(normalize, error, match):
    with pytest.raises(error, match=match):
        normalize_config(normalize)
    with pytest.raises(error, match=match):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=1, normalize=normalize)


def test_normalize_off_leaves_the_arrays_untouched():
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=1)
    model = team.models["agent_0"]
    x = np.ones((2, 2), dtype=np.float32)
    assert model.normalizer is None and model.model_obs(x) is x and model.model_states(x) is x
