"""DecoTeam and the Deco learners on a tiny env: the algorithm's maths, SB3 integration and bad input."""

import functools
import json
import os

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

from sb3_deco import (
    DecoTeam,
    QCentral,
    QDecentral,
    QDeco,
    QIndependent,
    VCentral,
    VDecentral,
    VDeco,
    VIndependent,
)
from sb3_deco.common.agent.losses import counterfactual_advantage
from sb3_deco.common.vec_env.joint import flat_state_part, state_part_dim
from tests import conftest
from tests.conftest import TinyTeamEnv

ALGOS = [QDeco, VDeco, QCentral, VCentral, QDecentral, VDecentral, QIndependent, VIndependent]
SMALL = dict(n_steps=8, batch_size=16, n_epochs=2, estimator_batch_size=16, estimator_epochs=2)


make_team = functools.partial(conftest.make_team, n_envs=2, seed=0, **SMALL)


def all_parameters(team) -> th.Tensor:
    tensors = []
    for model in team.models.values():
        tensors += [p.detach().flatten() for p in model.policy.parameters()]
        if model.uses_reward_estimator:
            tensors += [p.detach().flatten() for p in model.reward_estimator.parameters()]
    return th.cat(tensors)


def test_counterfactual_advantage_has_zero_mean_under_policy():
    gen = th.Generator().manual_seed(0)
    q = th.randn(64, 5, generator=gen)
    probs = th.softmax(th.randn(64, 5, generator=gen), dim=1)
    per_action = th.stack([counterfactual_advantage(q, probs, th.full((64,), b)) for b in range(5)], dim=1)
    np.testing.assert_allclose((probs * per_action).sum(1).numpy(), 0.0, atol=1e-6)
    # and it is not trivially zero
    assert per_action.abs().max() > 0.1


def test_q_deco_rollout_advantages_match_critic_and_have_zero_policy_mean():
    team = make_team(QDeco, n_epochs=0, q_advantage="critic").learn(16)
    model = team.models["agent_1"]
    buf = model.rollout_buffer
    obs = th.as_tensor(buf.flat("observations"))
    q = model.policy.critic_values(th.as_tensor(buf.flat("states"))).detach()
    probs = model.policy.action_probabilities(obs).detach()
    actions = th.as_tensor(buf.flat("actions").reshape(-1))
    np.testing.assert_allclose(
        buf.advantages.reshape(-1), counterfactual_advantage(q, probs, actions).numpy(), rtol=1e-5, atol=1e-6
    )
    per_action = th.stack([counterfactual_advantage(q, probs, th.full_like(actions, b)) for b in range(2)], 1)
    np.testing.assert_allclose((probs * per_action).sum(1).numpy(), 0.0, atol=1e-6)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("terminate", [False, True])
def test_bootstrap_at_truncation_not_termination(algo, terminate):
    gamma = 0.9
    # One episode of 4 steps fills one rollout exactly; TD(0) targets make the last step's target readable.
    team = DecoTeam(
        algo,
        lambda: TinyTeamEnv(n_agents=2, length=4, terminate=terminate),
        nx.complete_graph(2),
        n_envs=1,
        seed=3,
        n_steps=4,
        n_epochs=0,
        gamma=gamma,
        gae_lambda=0.0,
        normalize_advantage=False,
    ).learn(4)
    model = team.models["agent_0"]
    buf = model.rollout_buffer
    assert buf.truncated[-1, 0] == (not terminate)
    # The critic's reward: r̂ = R(s, a; λ) for Deco, r̄ for Central, r^i for Decentral and Independent.
    reward = model._training_rewards()[-1, 0]
    if model.reward_source == "private":
        assert reward == buf.private_rewards[-1, 0]
    terminal_state = buf.terminal_states[-1]
    terminal_obs = th.as_tensor(buf.terminal_obs[-1])
    with th.no_grad():
        if model.joint_critic:
            # Σ_b π(b | o') Q(s', (b, a'^{-i})): each own action substituted into agent 0's block (columns 0:2).
            joint = np.repeat(buf.terminal_joint_actions[-1], 2, axis=0)
            joint[:, 0:2] = np.eye(2)
            critic = model.policy.critic_values(
                th.as_tensor(np.concatenate([np.repeat(terminal_state, 2, 0), joint], 1))
            )
            critic = critic.reshape(1, 2)
        else:
            critic = model.policy.critic_values(model._critic_x(terminal_state, buf.terminal_obs[-1]))
        if model.critic_kind == "q":
            terminal_value = float((model.policy.action_probabilities(terminal_obs) * critic).sum())
        else:
            terminal_value = float(critic)
    expected = reward + (0.0 if terminate else gamma * terminal_value)
    assert buf.returns[-1, 0] == pytest.approx(expected, rel=1e-5, abs=1e-6)
    # The terminal state is the final observation of the episode, not the reset one.
    np.testing.assert_allclose(buf.last_states[0, 1::2], 0.0)  # a fresh episode starts at t = 0
    np.testing.assert_allclose(terminal_state[1::2], 1.0)  # the final step has t / length = 1


@pytest.mark.parametrize("algo", ALGOS)
def test_save_load_round_trip_gives_identical_actions(algo, tmp_path):
    team = make_team(algo).learn(32)
    team.save(str(tmp_path / "team"))
    meta = json.loads((tmp_path / "team" / "team.json").read_text())
    assert meta["algorithm"] == algo.__name__ and meta["agents"] == team.agents
    assert sorted(map(tuple, meta["graph_edges"])) == [("agent_0", "agent_1"), ("agent_1", "agent_2")]
    loaded = DecoTeam.load(str(tmp_path / "team"), env=lambda: TinyTeamEnv())
    rng = np.random.default_rng(0)
    batch = {a: rng.uniform(-1, 1, (50, 2)).astype(np.float32) for a in team.agents}
    a1, _ = team.predict(batch, deterministic=True)
    a2, _ = loaded.predict(batch, deterministic=True)
    for agent in team.agents:
        np.testing.assert_array_equal(a1[agent], a2[agent])
        if algo.uses_reward_estimator:
            saved = team.models[agent].reward_estimator.parameters_vector()
            assert th.equal(saved, loaded.models[agent].reward_estimator.parameters_vector())
    # A single agent's file is a plain SB3-style model.
    alone = algo.load(str(tmp_path / "team" / "agent_2.zip"))
    action, _ = alone.predict(batch["agent_2"], deterministic=True)
    np.testing.assert_array_equal(action, a1["agent_2"])
    # The loaded team keeps training.
    loaded.learn(16)
    assert loaded.num_timesteps == 16


def test_load_rejects_mismatch_and_corruption(tmp_path):
    path = tmp_path / "team"
    make_team(QDeco).learn(16).save(str(path))
    with pytest.raises(ValueError, match="agents"):
        DecoTeam.load(str(path), env=lambda: TinyTeamEnv(n_agents=4))
    with pytest.raises(ValueError, match="does not match"):
        DecoTeam.load(str(path), env=lambda: TinyTeamEnv(continuous=True))
    (path / "agent_1.zip").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="corrupted model file"):
        DecoTeam.load(str(path), env=lambda: TinyTeamEnv())
    (path / "team.json").write_text("{ broken")
    with pytest.raises(ValueError, match="corrupted"):
        DecoTeam.load(str(path), env=lambda: TinyTeamEnv())


def test_callback_false_stops_every_agent_at_the_same_step():
    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 20

    team = make_team(QDeco)
    team.learn(200, callback=StopAt())
    counts = {m.num_timesteps for m in team.models.values()}
    assert counts == {20}


def test_function_callbacks_and_checkpoints_per_agent(tmp_path):
    calls = []

    def fn(locals_, globals_):
        calls.append(locals_["self"].agent_index)
        return True

    team = make_team(QDeco)
    team.learn(32, callback=[fn, CheckpointCallback(save_freq=8, save_path=str(tmp_path), name_prefix="ck")])
    assert set(calls) == {0, 1, 2} and len(calls) == 3 * 16
    files = sorted(os.listdir(tmp_path))
    for agent in team.agents:
        assert f"ck_{agent}_16_steps.zip" in files


@pytest.mark.parametrize("algo", ALGOS)
def test_same_seed_same_run(algo):
    a = make_team(algo, seed=7).learn(48)
    b = make_team(algo, seed=7).learn(48)
    c = make_team(algo, seed=8).learn(48)
    assert th.equal(all_parameters(a), all_parameters(b))
    assert not th.equal(all_parameters(a), all_parameters(c))


def test_agents_start_different_but_estimators_start_identical():
    team = make_team(QDeco)
    models = list(team.models.values())
    p0 = th.nn.utils.parameters_to_vector(models[0].policy.parameters())
    p1 = th.nn.utils.parameters_to_vector(models[1].policy.parameters())
    assert not th.equal(p0, p1)
    l0, l1 = (m.reward_estimator.parameters_vector() for m in models[:2])
    assert th.equal(l0, l1)


def test_consensus_runs_after_local_fits_and_logs(tmp_path):
    team = make_team(VDeco, tensorboard_log=str(tmp_path), consensus={"rounds": 50}, config={"monitor_dir": None})
    team.learn(64, progress_bar=True)
    # Mixing shrinks the disagreement that the local fits (on different private rewards) create.
    before, after = (
        team.last_metrics["team/disagreement_before_mixing"],
        team.last_metrics["team/consensus_disagreement"],
    )
    assert 0 < after < 0.7 * before
    assert "team/estimator_r2" in team.last_metrics
    run = tmp_path / "VDeco_1"
    assert sorted(os.listdir(run)) == ["agent_0", "agent_1", "agent_2", "team", "team.monitor.csv"]
    for sub in ["agent_0", "team"]:
        assert any(f.startswith("events.out.tfevents") for f in os.listdir(run / sub))
    rows = (run / "team.monitor.csv").read_text().splitlines()
    assert rows[0].startswith("#") and rows[1] == "r,l,t,score"
    assert len(rows) - 2 == 2 * (32 // 5)  # 2 env copies, 32 steps each, episodes of 5
    returns = [float(r.split(",")[0]) for r in rows[2:]]
    assert all(np.isfinite(returns)) and all(int(r.split(",")[1]) == 5 for r in rows[2:])


def test_verbose_prints_one_team_line_per_log_interval(capsys):
    make_team(QDeco, verbose=1).learn(48, log_interval=1)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("iter")]
    assert len(lines) == 3 and "team return" in lines[-1]


def test_predict_single_and_batched_and_evaluate_paired():
    team = make_team(QDeco).learn(16)
    env = TinyTeamEnv()
    obs, _ = env.reset(seed=0)
    actions, state = team.predict(obs, deterministic=True)
    assert state is None and set(actions) == set(team.agents)
    assert all(np.asarray(a).shape == () for a in actions.values())
    env.step(actions)
    r1 = team.evaluate(5, seed=11, return_episode_rewards=True)
    r2 = team.evaluate(5, seed=11, return_episode_rewards=True)
    np.testing.assert_array_equal(r1, r2)
    mean, std = team.evaluate(5, seed=11)
    assert mean == pytest.approx(float(np.mean(r1))) and std >= 0


def test_env_instance_with_ezpickle_gives_copies():
    team = DecoTeam(QDeco, TinyTeamEnv(n_agents=2), nx.complete_graph(2), n_envs=3, **SMALL)
    assert len(team.joint_env.envs) == 3 and len({id(e) for e in team.joint_env.envs}) == 3


def test_bad_input_raises_value_errors():
    team = make_team(QDeco)
    with pytest.raises(ValueError, match="DecoTeam"):
        team.models["agent_0"].learn(10)
    with pytest.raises(ValueError, match="do not match the agents"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(4), **SMALL)
    with pytest.raises(ValueError, match="disconnected"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.empty_graph(3), **SMALL)
    with pytest.raises(ValueError, match="doubly stochastic"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), consensus={"weights": np.ones((3, 3))}, **SMALL)

    class DictActions(TinyTeamEnv):
        def action_space(self, agent):
            return spaces.Dict({"move": spaces.Discrete(2)})

    with pytest.raises(ValueError, match="QDeco does not support agent_0's action space Dict"):
        DecoTeam(QDeco, lambda: DictActions(), nx.path_graph(3), **SMALL)
    with pytest.raises(ValueError, match="objective"):
        make_team(QDeco, objective="episodic")
    with pytest.raises(ValueError, match="critic_input"):
        make_team(QDeco, critic_input="joint")
    with pytest.raises(ValueError, match="normalize_advantage"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_steps=1, n_envs=1)

    class NoPickle(TinyTeamEnv):
        def __init__(self):
            super().__init__()
            del self._ezpickle_args, self._ezpickle_kwargs

    with pytest.raises(ValueError, match="factory"):
        DecoTeam(QDeco, NoPickle(), nx.path_graph(3), n_envs=2, **SMALL)
    bad = make_team(QDeco, env_kwargs={"bad_reward": True})
    with pytest.raises(ValueError, match="non-finite reward from agent"):
        bad.learn(16)


@pytest.mark.parametrize("algo", [QDeco, VDeco, QCentral, QDecentral])
def test_box_actions_train_and_round_trip(algo, tmp_path):
    team = make_team(algo, env_kwargs={"continuous": True}).learn(32)
    model = team.models["agent_0"]
    assert isinstance(model.action_space, spaces.Box)
    assert model.rollout_buffer.joint_actions.shape[-1] == 3
    assert np.abs(model.rollout_buffer.joint_actions).max() <= 1.0  # executed, i.e. clipped
    team.save(str(tmp_path / "box"))
    loaded = DecoTeam.load(str(tmp_path / "box"), env=lambda: TinyTeamEnv(continuous=True))
    obs = {a: np.full((4, 2), 0.3, dtype=np.float32) for a in team.agents}
    for agent in team.agents:
        np.testing.assert_array_equal(
            team.predict(obs, deterministic=True)[0][agent], loaded.predict(obs, deterministic=True)[0][agent]
        )


def test_q_deco_box_baseline_is_the_mean_q_under_the_policy():
    team = make_team(QDeco, env_kwargs={"continuous": True}, n_epochs=0).learn(16)
    model = team.models["agent_1"]
    model.n_baseline_samples = 4000  # for the five rows checked, not for the whole rollout
    buf = model.rollout_buffer
    states, obs, joint = buf.flat("states")[:5], buf.flat("observations")[:5], buf.flat("joint_actions")[:5]
    _, baseline = model._q_and_baseline(states, obs, joint, None)
    with th.no_grad():
        dist = model.policy.get_distribution(th.as_tensor(obs))
        x = th.as_tensor(states)
        draws = th.stack([model.q_values(x, dist.sample()) for _ in range(4000)])
    # Ã = Q(s, a) − baseline has mean ≈ 0 under π (Monte-Carlo error only).
    np.testing.assert_allclose(
        (draws - baseline).mean(0).numpy(), 0.0, atol=3 * float(draws.std(0).max()) / 4000**0.5 + 1e-6
    )
    assert float(draws.std(0).max()) > 0, "Q must depend on the own action"


class ShiftedActionEnv(TinyTeamEnv):
    """TinyTeamEnv with ``Discrete(2, start=1)`` actions; it records every action it is sent."""

    def __init__(self):
        super().__init__(n_agents=2)
        self.sent: list[int] = []

    def action_space(self, agent):
        return spaces.Discrete(2, start=1)

    def step(self, actions):
        for action in actions.values():
            assert self.action_space("agent_0").contains(action), action
            self.sent.append(int(action))
        return super().step({a: int(v) - 1 for a, v in actions.items()})


@pytest.mark.parametrize("algo", [QDeco, VDeco, QCentral])
def test_discrete_start_actions_are_sent_shifted_and_encoded_from_zero(algo):
    team = DecoTeam(algo, ShiftedActionEnv, nx.complete_graph(2), n_envs=1, seed=0, n_steps=8, batch_size=8, n_epochs=1)
    team.learn(16)
    sent = team.joint_env.envs[0].sent
    assert set(sent) == {1, 2}
    model = team.models["agent_0"]
    policy_actions = model.rollout_buffer.actions.reshape(-1)
    assert set(policy_actions.astype(int)) <= {0, 1}, "the buffer keeps the policy's 0-based index"
    # The joint action's one-hot block of agent 0 is the executed action minus start.
    joint = model.rollout_buffer.joint_actions.reshape(-1, 4)
    np.testing.assert_array_equal(joint[:, :2].argmax(axis=1), policy_actions.astype(int))
    actions, _ = team.predict({a: np.zeros((5, 2), np.float32) for a in team.agents}, deterministic=True)
    assert all(set(np.asarray(v).tolist()) <= {1, 2} for v in actions.values())


class FactoredActionEnv(TinyTeamEnv):
    """Agent 0 acts in MultiDiscrete([3, 2], start=[1, 0]), agent 1 in MultiBinary(3); every action is checked."""

    def __init__(self):
        super().__init__(n_agents=2)

    def action_space(self, agent):
        if agent == "agent_0":
            return spaces.MultiDiscrete([3, 2], start=[1, 0])
        return spaces.MultiBinary(3)

    def step(self, actions):
        for agent, action in actions.items():
            assert self.action_space(agent).contains(np.asarray(action, dtype=self.action_space(agent).dtype)), action
        moves = {"agent_0": int(actions["agent_0"][0] > 1), "agent_1": int(np.asarray(actions["agent_1"]).sum() > 1)}
        return super().step(moves)


@pytest.mark.parametrize("algo", [QDeco, VDeco, QCentral, QDecentral])
def test_multi_discrete_and_multi_binary_actions_train_predict_and_round_trip(algo, tmp_path):
    team = DecoTeam(algo, FactoredActionEnv, nx.complete_graph(2), n_envs=2, seed=0, n_steps=8, batch_size=16)
    team.learn(48)
    model = team.models["agent_0"]
    # The joint action holds agent 0's two one-hot factors (3 + 2 columns, start removed) and agent 1's 3 bits.
    joint = model.rollout_buffer.joint_actions.reshape(-1, 8)
    assert np.all(joint[:, :3].sum(axis=1) == 1) and np.all(joint[:, 3:5].sum(axis=1) == 1)
    assert set(np.unique(joint[:, 5:])) <= {0.0, 1.0}
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=FactoredActionEnv)
    obs = {a: np.random.default_rng(0).uniform(-1, 1, (6, 2)).astype(np.float32) for a in team.agents}
    first, _ = team.predict(obs, deterministic=True)
    again, _ = loaded.predict(obs, deterministic=True)
    env = FactoredActionEnv()
    for agent in team.agents:
        np.testing.assert_array_equal(first[agent], again[agent])
        assert all(env.action_space(agent).contains(a.astype(env.action_space(agent).dtype)) for a in first[agent])


class DictObsEnv(TinyTeamEnv):
    """Observations as Dict spaces: a Box part and a Discrete part (the step count)."""

    def observation_space(self, agent):
        return spaces.Dict({"pos": spaces.Box(-10.0, 10.0, (1,), np.float32), "t": spaces.Discrete(self.length + 1)})

    def _obs(self):
        return {a: {"pos": np.array([self.x[i]], np.float32), "t": self.t} for i, a in enumerate(self.possible_agents)}


@pytest.mark.parametrize("algo", [QDeco, VDecentral])
def test_dict_observations_are_flattened_for_every_model(algo, tmp_path):
    team = DecoTeam(algo, DictObsEnv, nx.path_graph(3), n_envs=2, seed=0, n_steps=8, batch_size=16)
    model = team.models["agent_0"]
    # Box(1) + one-hot Discrete(6): 7 floats per agent, 21 in the global state.
    assert model.observation_space.shape == (7,) and model.state_dim == 21
    team.learn(32)
    env = DictObsEnv()
    obs, _ = env.reset(seed=1)
    single, _ = team.predict(obs, deterministic=True)
    batch, _ = team.predict({a: [obs[a], obs[a]] for a in obs}, deterministic=True)
    assert all(np.asarray(batch[a]).shape == (2,) and batch[a][0] == single[a] for a in obs)
    mean, _ = team.evaluate(3, seed=0)
    assert np.isfinite(mean)
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=DictObsEnv)
    assert loaded.predict(obs, deterministic=True)[0] == single


def test_learn_runs_on_one_torch_thread_by_default_and_restores_the_setting():
    seen = []
    previous = th.get_num_threads()
    th.set_num_threads(2)
    try:
        team = make_team(QDeco)
        team.learn(16, callback=lambda locals_, globals_: seen.append(th.get_num_threads()) or True)
        assert set(seen) == {1} and th.get_num_threads() == 2
        seen.clear()
        team.torch_threads = None
        team.learn(16, callback=lambda locals_, globals_: seen.append(th.get_num_threads()) or True)
        assert set(seen) == {2}
    finally:
        th.set_num_threads(previous)


class ImageObsEnv(TinyTeamEnv):
    """Channel-last uint8 images (12×12×3): each agent sees a bright column where it stands."""

    def __init__(self):
        super().__init__(n_agents=2)

    def observation_space(self, agent):
        return spaces.Box(0, 255, (12, 12, 3), np.uint8)

    def _obs(self):
        out = {}
        for i, agent in enumerate(self.possible_agents):
            image = np.zeros((12, 12, 3), np.uint8)
            image[:, int(np.clip((self.x[i] + 1) * 5.5, 0, 11)), i] = 255
            out[agent] = image
        return out


@pytest.mark.parametrize("algo", [QDeco, VDeco])
def test_channel_last_images_train_with_cnn_policy_predict_save_and_load(algo, tmp_path):
    team = DecoTeam(
        algo, ImageObsEnv, nx.complete_graph(2), n_envs=2, seed=0, n_steps=8, batch_size=16, policy="CnnPolicy"
    )
    model = team.models["agent_0"]
    assert model.observation_space.shape == (3, 12, 12), "transposed to channel-first, as SB3 does"
    assert type(model.policy.features_extractor).__name__ == "SmallCNN"
    team.learn(32)
    # The global state holds each view average-pooled to 8x8 per channel, scaled to [0, 1].
    states = model.rollout_buffer.states
    assert 0 < states.max() <= 1.0 and states.min() >= 0 and model.state_dim == 2 * 3 * 8 * 8
    env = ImageObsEnv()
    obs, _ = env.reset(seed=0)
    single, _ = team.predict(obs, deterministic=True)
    batch, _ = team.predict({a: np.stack([o, o]) for a, o in obs.items()}, deterministic=True)
    assert all(batch[a][0] == single[a] for a in obs)
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=ImageObsEnv)
    assert loaded.predict(obs, deterministic=True)[0] == single
    assert np.isfinite(loaded.evaluate(2, seed=0)[0])


class RecordingEnv(TinyTeamEnv):
    """TinyTeamEnv that records agent_2's actions."""

    def __init__(self):
        super().__init__(n_agents=3)
        self.sent: list[int] = []

    def step(self, actions):
        self.sent.append(int(actions["agent_2"]))
        return super().step(actions)


@pytest.mark.parametrize("algo", [QDeco, VCentral, QCentral])
def test_a_team_within_an_env_trains_on_its_own_rewards_while_others_act_fixed(algo, tmp_path):
    fixed = {"agent_2": lambda obs: np.ones(len(obs), dtype=np.int64)}
    team = DecoTeam(
        algo,
        RecordingEnv,
        nx.path_graph(["agent_0", "agent_1"]),
        n_envs=1,
        seed=0,
        fixed_policies=fixed,
        n_steps=8,
        batch_size=8,
        n_epochs=1,
    )
    assert team.agents == ["agent_0", "agent_1"] and team.env_agents == ["agent_0", "agent_1", "agent_2"]
    team.learn(16)
    assert set(team.joint_env.envs[0].sent) == {1}
    buf = team.models["agent_1"].rollout_buffer
    own = np.stack([team.models[a].rollout_buffer.private_rewards for a in team.agents])
    np.testing.assert_allclose(buf.team_rewards, own.mean(axis=0), atol=1e-6)  # agent_2's reward is not in r̄
    assert buf.joint_actions.shape[-1] == 6, "the fixed agent's action is part of the joint action"
    obs, _ = RecordingEnv().reset(seed=0)
    actions, _ = team.predict(obs, deterministic=True)
    assert actions["agent_2"] == 1 and set(actions) == set(obs)
    team.save(str(tmp_path / "t"))
    with pytest.raises(ValueError, match=r"fixed policies for \['agent_2'\]"):
        DecoTeam.load(str(tmp_path / "t"), env=RecordingEnv)
    loaded = DecoTeam.load(str(tmp_path / "t"), env=RecordingEnv, fixed_policies=fixed)
    assert loaded.predict(obs, deterministic=True)[0] == actions


def test_fixed_policies_must_name_env_agents_and_leave_a_learner():
    with pytest.raises(ValueError, match="not agents of the env"):
        DecoTeam(QDeco, RecordingEnv, nx.path_graph(3), fixed_policies={"adversary": lambda o: o})
    everyone = {a: (lambda o: np.zeros(len(o), np.int64)) for a in ["agent_0", "agent_1", "agent_2"]}
    with pytest.raises(ValueError, match="at least one learner"):
        DecoTeam(QDeco, RecordingEnv, nx.path_graph(3), fixed_policies=everyone)


def test_image_state_parts_are_block_means_scaled_to_one():
    space = spaces.Box(0, 255, (3, 16, 16), np.uint8)  # channel-first, as encoded
    images = np.random.default_rng(0).integers(0, 256, (5, 3, 16, 16)).astype(np.uint8)
    part = flat_state_part(space, images)
    want = images.reshape(5, 3, 8, 2, 8, 2).mean(axis=(3, 5)).reshape(5, -1) / 255.0
    assert part.shape == (5, state_part_dim(space)) == (5, 192)
    np.testing.assert_allclose(part, want, atol=1e-6)
    small = spaces.Box(0, 255, (1, 4, 4), np.uint8)  # below 8 px: kept as is
    np.testing.assert_allclose(
        flat_state_part(small, images[:, :1, :4, :4]), images[:, :1, :4, :4].reshape(5, -1) / 255.0, atol=1e-6
    )


class StatefulEnv(TinyTeamEnv):
    """TinyTeamEnv with its own ``state()``: the positions, or with ``image`` a 32×32×3 picture of them. With
    ``fails_after_end`` the state fails once the episode is over, as PettingZoo's multiwalker does after a fall."""

    def __init__(self, terminate: bool = True, fails_after_end: bool = True, image: bool = False):
        super().__init__(n_agents=3, terminate=terminate)
        self.fails_after_end, self.image = fails_after_end, image
        shape, dtype = ((32, 32, 3), np.uint8) if image else ((3,), np.float32)
        self.state_space = spaces.Box(0 if image else -10, 255 if image else 10, shape, dtype)

    def state(self):
        if self.fails_after_end and not self.agents:
            raise AttributeError("'NoneType' object has no attribute 'position'")
        if not self.image:
            return self.x.astype(np.float32)
        picture = np.zeros((32, 32, 3), np.uint8)
        for i, x in enumerate(self.x):
            picture[:, int(np.clip((x + 1) * 15.5, 0, 31)), i] = 200
        return picture


def test_a_state_that_fails_after_termination_is_not_read_there():
    team = DecoTeam(QDeco, StatefulEnv, nx.path_graph(3), n_envs=2, seed=0, **SMALL).learn(32)
    assert team.joint_env.uses_env_state and team.ep_info_buffer, "episodes terminated and were reset"
    assert team.models["agent_0"].state_dim == 3


def test_a_state_that_fails_after_truncation_warns_once_and_bootstraps_from_the_last_valid_state():
    team = DecoTeam(VDeco, lambda: StatefulEnv(terminate=False), nx.path_graph(3), n_envs=2, seed=0, **SMALL)
    with pytest.warns(RuntimeWarning) as caught:
        team.learn(32)  # 32 joint steps: 6 truncated episodes
    said = [str(w.message) for w in caught if "state()" in str(w.message)]
    assert len(said) == 1 and "tiny_team_v0's state() failed" in said[0] and "state_is_concat_obs" in said[0]
    buf = team.models["agent_0"].rollout_buffer
    truncated = buf.truncated
    assert truncated.sum() >= 2
    # the bootstrap state of a truncated step is the state the step started from, its last valid one
    np.testing.assert_array_equal(buf.terminal_states[truncated], buf.states[truncated])


def test_an_image_state_is_average_pooled_as_image_observations_are():
    team = DecoTeam(QDeco, lambda: StatefulEnv(image=True, fails_after_end=False), nx.path_graph(3), seed=0, **SMALL)
    assert team.joint_env.state_dim == 3 * 8 * 8, "pooled to 8x8 per channel, not 32*32*3 raw pixels"
    team.learn(8)
    env = StatefulEnv(image=True, fails_after_end=False)
    env.reset(seed=0)  # the team's copy 0 was first reset with seed 0 too
    picture = env.state()
    want = picture.reshape(8, 4, 8, 4, 3).mean(axis=(1, 3)).transpose(2, 0, 1).reshape(-1) / 255.0
    np.testing.assert_allclose(team.models["agent_0"].rollout_buffer.states[0, 0], want, atol=1e-6)


def test_the_reward_replay_grows_with_use_and_gives_the_same_run():
    """Storage is allocated as the replay fills (100k rows are not preallocated), and whether it is grown in one
    learn() or in several, and past the ring's wrap, the fits and so the parameters are the same."""
    one = make_team(QDeco, estimator_buffer_size=50)
    one.learn(80)  # 5 rollouts of 16 samples: the ring wraps after the fourth
    split = make_team(QDeco, estimator_buffer_size=50)
    for _ in range(5):
        split.learn(16, reset_num_timesteps=False)
    for agent in one.agents:
        a, b = one.models[agent].estimator.replay, split.models[agent].estimator.replay
        assert a["size"] == b["size"] == 50 and a["pos"] == b["pos"] == 30
        assert th.equal(a["inputs"], b["inputs"]) and th.equal(a["targets"], b["targets"])
    assert th.equal(all_parameters(one), all_parameters(split))
    big = make_team(QDeco, estimator_buffer_size=100_000).learn(32)
    assert len(big.models["agent_0"].estimator.replay["inputs"]) == 32, "only what was written"


def test_memory_above_the_limit_is_refused_before_it_is_allocated(tmp_path):
    with pytest.raises(MemoryError, match=r"memory_limit=1e-06 GiB: .*n_steps=8.*raise memory_limit"):
        make_team(QDeco, config={"memory_limit": 1e-6})
    team = make_team(QDeco, config={"memory_limit": 0.01}, estimator_buffer_size=10**7)
    with pytest.raises(
        MemoryError, match=r"memory_limit=0.01 GiB: replay [0-9.]+ GiB \(EstimatorConfig.buffer_size=10000000"
    ):
        team.learn(10**7)
    assert team.models["agent_0"].estimator.replay is None, "refused before any replay was allocated"
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(), config={"memory_limit": 0.01})
    with pytest.raises(MemoryError, match="EstimatorConfig.buffer_size=10000000"):
        loaded.learn(10**7)
    make_team(QDeco, config={"memory_limit": None}, estimator_buffer_size=10**7).learn(16)  # None checks nothing


@pytest.mark.parametrize(
    ("algo", "env_kwargs", "policy"),
    [(QDeco, {}, "MlpPolicy"), (VDeco, {"continuous": True}, "MlpPolicy"), (VDeco, {}, "CnnPolicy")],
)
def test_the_memory_estimate_counts_the_networks_before_they_are_built(algo, env_kwargs, policy):
    from sb3_deco.common.team.memory import learner_memory
    from sb3_deco.common.vec_env.agent_view import AgentVecEnv

    env = ImageObsEnv if policy == "CnnPolicy" else (lambda: TinyTeamEnv(**env_kwargs))
    team = DecoTeam(algo, env, nx.path_graph(len(env().possible_agents)), seed=0, policy=policy, **SMALL)
    built = team.models["agent_0"]
    plan = algo(policy, AgentVecEnv(team.joint_env, 0), _init_setup_model=False, **SMALL)
    planned, actual = learner_memory(plan, 100), learner_memory(built, 100)
    assert planned.rollout == actual.rollout and planned.replay == actual.replay > 0
    exact = not env_kwargs  # a Box head is counted with Beta's two layers, an upper bound on the Gaussian's
    assert planned.networks == actual.networks if exact else actual.networks < planned.networks < 1.2 * actual.networks
    # The terminal fields are memory maps, resident only where an episode is truncated (the estimate counts one).
    arrays = vars(built.rollout_buffer).items()
    n_arrays = sum(v.nbytes for k, v in arrays if isinstance(v, np.ndarray) and not k.startswith("terminal_"))
    assert n_arrays <= actual.rollout, "the buffer's arrays are within the estimate"


def test_predict_gives_fixed_agents_and_learners_the_same_kind_of_action():
    fixed = {"agent_2": lambda obs: [1] * len(obs)}  # a list of Python ints
    team = DecoTeam(QDeco, RecordingEnv, nx.path_graph(["agent_0", "agent_1"]), seed=0, fixed_policies=fixed, **SMALL)
    obs, _ = RecordingEnv().reset(seed=0)
    single, _ = team.predict(obs, deterministic=True)
    batch, _ = team.predict({a: np.stack([o, o]) for a, o in obs.items()}, deterministic=True)
    for actions, shape in ((single, ()), (batch, (2,))):
        kinds = {(type(a), a.dtype, a.shape) for a in actions.values()}
        assert kinds == {(np.ndarray, np.dtype(np.int64), shape)}, kinds
