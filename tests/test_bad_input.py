"""Bad input fails before training with a message that names the problem and says what to do."""

import io
import re
import shutil
import zipfile

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_deco import DecoTeam, QDecentral, QDeco, VDeco
from sb3_deco.common.agent.base_algorithm import TrainingDivergedError
from sb3_deco_envs.spread import mpe_spread as simple_spread_v3
from tests.conftest import TinyTeamEnv

SMALL = dict(n_steps=8, batch_size=16, n_epochs=1, estimator_batch_size=16)


@pytest.mark.parametrize("as_instance", [False, True])
def test_aec_envs_are_refused_with_the_conversion_to_use(as_instance):
    env = simple_spread_v3.env(N=3) if as_instance else (lambda: simple_spread_v3.env(N=3))
    with pytest.raises(ValueError, match="AEC env.*aec_to_parallel"):
        DecoTeam(QDeco, env, nx.cycle_graph(3))


@pytest.mark.parametrize("graph", [None, [(0, 1), (1, 2)], "ring"])
def test_graph_must_be_a_networkx_graph(graph):
    with pytest.raises(ValueError, match=r"graph must be a networkx.Graph.*cycle_graph\(3\)"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), graph)


@pytest.mark.parametrize("n_envs", [1.5, "2", True, 0, -1])
def test_n_envs_must_be_a_positive_integer(n_envs):
    with pytest.raises(ValueError, match="n_envs must be an integer >= 1"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=n_envs)
    assert DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=np.int64(2)).n_envs == 2


class TextObsEnv(TinyTeamEnv):
    def observation_space(self, agent):
        return spaces.Text(5)


def test_unsupported_observation_spaces_name_the_agent_and_the_fix():
    with pytest.raises(ValueError, match=r"agent_0's observation space Text.*supersuit.flatten_v0"):
        DecoTeam(QDeco, lambda: TextObsEnv(), nx.path_graph(3))


def test_joint_critics_accept_agents_with_different_action_spaces():
    # The canonical [s, a^1..a^N] layout means the same to every agent, so Q-Decentral may mix them.
    team = DecoTeam(QDecentral, lambda: TinyTeamEnv(heterogeneous=True), nx.path_graph(3), n_envs=2, **SMALL)
    team.learn(32)
    assert team.models["agent_0"].policy.critic_input_dim == team.models["agent_1"].policy.critic_input_dim


class NoPickleEnv(TinyTeamEnv):
    """An instance that cannot be copied (no EzPickle arguments)."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._ezpickle_args = self._ezpickle_kwargs = None


def test_load_errors_name_the_real_problem(tmp_path):
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(n_agents=4), nx.path_graph(4), n_envs=2, **SMALL).learn(16)
    team.save(str(tmp_path / "t"))
    # A 3-agent env: the agents are blamed, not a graph the user never passed.
    with pytest.raises(ValueError, match=r"env's agents .*do not match the saved team's agents"):
        DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=3))
    # A plain instance loads with one copy, although the team was saved with two.
    loaded = DecoTeam.load(str(tmp_path / "t"), env=NoPickleEnv(n_agents=4))
    assert loaded.n_envs == 1
    # A truncated zip is called corrupted, not a mismatch with the env.
    shutil.copytree(tmp_path / "t", tmp_path / "cut")
    data = (tmp_path / "cut" / "agent_1.zip").read_bytes()
    (tmp_path / "cut" / "agent_1.zip").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"corrupted model file .*agent_1.zip"):
        DecoTeam.load(str(tmp_path / "cut"), env=lambda: TinyTeamEnv(n_agents=4))


class NotTensorData:
    """An object that torch's weights-only loader refuses to unpickle."""


@pytest.mark.parametrize("safe", [True, False])
def test_a_tensor_entry_holding_other_objects_is_called_corrupted(tmp_path, safe):
    DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=2, **SMALL).save(str(tmp_path / "t"))
    file = tmp_path / "t" / "agent_1.zip"
    with zipfile.ZipFile(file) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    blob = io.BytesIO()
    th.save({"weight": NotTensorData()}, blob)
    entries["policy.pth"] = blob.getvalue()
    with zipfile.ZipFile(file, "w") as archive:  # valid checksums: only the unpickler can tell
        for name, data in entries.items():
            archive.writestr(name, data)
    message = r"corrupted model file .*agent_1.zip'?: .*NotTensorData.*; re-save the team or restore the file$"
    with pytest.raises(ValueError, match=message) as info:
        DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(), safe=safe)
    assert "\n" not in str(info.value)


def test_an_agent_file_loaded_by_another_algorithm_class_names_both(tmp_path):
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=2, **SMALL)
    team.save(str(tmp_path / "t"))
    view = team.models["agent_0"].get_env()
    message = r"holds a QDeco model \(sb3_deco.qdeco.qdeco:QDeco\), not a VDeco one: load it with QDeco.load"
    with pytest.raises(ValueError, match=message):
        VDeco.load(str(tmp_path / "t" / "agent_0.zip"), env=view)
    # A zip on its own (no team.json beside it) records its class too; SB3 adds the missing ".zip".
    shutil.copy(tmp_path / "t" / "agent_0.zip", tmp_path / "alone.zip")
    with pytest.raises(ValueError, match=message):
        VDeco.load(str(tmp_path / "alone"), env=view)
    with pytest.raises(ValueError, match=r"holds a QDeco model .*not a QDecentral one"):
        QDecentral.load(str(tmp_path / "alone.zip"), env=view)  # a subclass of QDeco with other networks
    assert type(QDeco.load(str(tmp_path / "alone.zip"), env=view)) is QDeco


def test_a_loaded_team_keeps_its_verbosity(tmp_path):
    DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), verbose=1, **SMALL).save(str(tmp_path / "t"))
    assert DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv()).verbose == 1
    assert DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(), verbose=0).verbose == 0


@pytest.mark.parametrize("algo", [QDeco, VDeco])
@pytest.mark.parametrize(("rate", "clip"), [(1e8, None), (1e38, 10.0)])
def test_a_diverging_estimator_stops_with_a_named_error(algo, rate, clip):
    # Unclipped, a large step diverges; clipped (the default), only an absurd one does.
    team = DecoTeam(
        algo,
        lambda: TinyTeamEnv(),
        nx.path_graph(3),
        n_envs=2,
        estimator_learning_rate=rate,
        estimator_max_grad_norm=clip,
        **SMALL,
    )
    diverged = r"agent_\d's reward estimator diverged.*optimizer_class=torch.optim.Adam"
    with pytest.raises(TrainingDivergedError, match=diverged):
        team.learn(64)


def test_a_diverging_policy_stops_with_a_named_error():
    team = DecoTeam(
        QDeco,
        lambda: TinyTeamEnv(),
        nx.path_graph(3),
        n_envs=2,
        learning_rate=1e30,
        critic_learning_rate=1e30,
        max_grad_norm=1e30,
        policy_kwargs={"optimizer_class": th.optim.SGD},
        **SMALL,
    )
    with pytest.raises(TrainingDivergedError, match=r"agent_\d's policy diverged.*learning_rate"):
        team.learn(256)


class LeavingAgentEnv(TinyTeamEnv):
    """agent_2 is done after two steps while the others go on."""

    def step(self, actions):
        obs, rewards, terms, truncs, infos = super().step(actions)
        if self.t == 2:
            terms["agent_2"] = True
        return obs, rewards, terms, truncs, infos


def test_an_agent_that_leaves_early_is_named_with_what_to_do():
    team = DecoTeam(QDeco, lambda: LeavingAgentEnv(), nx.path_graph(3), n_envs=1, **SMALL)
    with pytest.raises(ValueError, match=r"\['agent_2'\] ended the episode .*\['agent_0', 'agent_1'\] go on.*Keep"):
        team.learn(16)


# ------------------------------------------------------------------ predict's observation
@pytest.fixture(scope="module")
def tiny_team():
    return DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), **SMALL)


def test_predict_names_a_missing_agent_and_acts_for_those_present_with_partial(tiny_team):
    obs, _ = TinyTeamEnv().reset(seed=0)
    del obs["agent_1"]
    with pytest.raises(ValueError, match=r"observation lacks the agent\(s\) \['agent_1'\]: .*partial=True"):
        tiny_team.predict(obs)
    actions, _ = tiny_team.predict(obs, partial=True)
    assert sorted(actions) == ["agent_0", "agent_2"]


def test_predict_names_the_agent_and_the_shapes_of_a_wrong_observation(tiny_team):
    obs, _ = TinyTeamEnv().reset(seed=0)
    obs["agent_2"] = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match=r"agent_2's observation has shape \(3,\); .*expects \(2,\)"):
        tiny_team.predict(obs)
    batch = {a: np.zeros((4, 2), np.float32) for a in tiny_team.agents}  # a batch of 4 passes
    assert np.shape(tiny_team.predict(batch)[0]["agent_0"]) == (4,)


@pytest.mark.parametrize("observation", [[np.zeros(2)] * 3, np.zeros((3, 2)), "agent_0"])
def test_predict_refuses_anything_but_a_dict_with_a_clear_message(tiny_team, observation):
    with pytest.raises(ValueError, match=r"observation must be a dict agent -> observation .*got (list|ndarray|str)"):
        tiny_team.predict(observation)


# ------------------------------------------------------------------ range checks
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gamma": 1.5}, r"gamma must be a number in \(0, 1\], got 1.5"),
        ({"gamma": 0.0}, r"gamma must be a number in \(0, 1\], got 0.0"),
        ({"gae_lambda": -0.1}, r"gae_lambda must be a number in \[0, 1\], got -0.1"),
        ({"learning_rate": -0.1}, r"learning_rate must be a number >= 0, got -0.1"),
        ({"learning_rate": lambda p: -p}, r"learning_rate \(a schedule, at progress 1\) must be a number >= 0"),
        ({"critic_learning_rate": float("nan")}, r"critic_learning_rate must be a number >= 0, got nan"),
        ({"clip_range": -1}, r"clip_range must be a number > 0, got -1"),
        ({"ent_coef": -0.01}, r"ent_coef must be a number >= 0"),
        ({"vf_coef": -1}, r"vf_coef must be a number >= 0"),
        ({"max_grad_norm": 0}, r"max_grad_norm must be a number > 0"),
        ({"n_steps": 0}, r"n_steps must be an integer >= 1, got 0"),
        ({"batch_size": 0}, r"batch_size must be an integer >= 1, got 0"),
        ({"n_epochs": -1}, r"n_epochs must be an integer >= 0, got -1"),
        ({"n_epochs": 1.5}, r"n_epochs must be an integer >= 0, got 1.5"),
        ({"estimator_learning_rate": -1.0}, r"estimator_learning_rate must be a number >= 0"),
        ({"mu_learning_rate": -0.5}, r"mu_learning_rate must be a number >= 0"),
        ({"estimator_batch_size": 0}, r"estimator_batch_size must be an integer >= 1"),
        ({"estimator_epochs": -2}, r"estimator_epochs must be an integer >= 0"),
        ({"estimator_buffer_size": -1}, r"estimator_buffer_size must be an integer >= 0"),
        ({"estimator_max_grad_norm": -1.0}, r"estimator_max_grad_norm must be a number > 0"),
        ({"n_baseline_samples": 0}, r"n_baseline_samples must be an integer >= 1"),
        ({"config": {"env_workers": -1}}, r"env_workers must be an integer >= 0"),
        ({"config": {"torch_threads": 0}}, r"torch_threads must be an integer >= 1"),
        ({"config": {"memory_limit": 0}}, r"memory_limit must be a number > 0"),
    ],
)
def test_out_of_range_numbers_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message) as info:
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), **{**SMALL, **kwargs})
    assert "\n" not in str(info.value)


def test_a_batch_larger_than_the_rollout_is_warned_about_once_as_sb3_does():
    with pytest.warns(UserWarning, match=r"batch_size=16 is larger than the rollout \(n_steps \* n_envs = 8 \* 1"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), **SMALL)
    with pytest.warns(UserWarning, match=r"batch_size=12 does not divide the rollout .* truncated minibatch of 4"):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=2, **{**SMALL, "batch_size": 12})


@pytest.mark.parametrize("steps", [0, -5, 2.5])
def test_learn_refuses_fewer_than_one_step(steps):
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), n_envs=2, **SMALL)
    with pytest.raises(ValueError, match=rf"total_timesteps must be an integer >= 1 .*got {steps}"):
        team.learn(steps)
    assert team.num_timesteps == 0


@pytest.mark.parametrize(
    ("graph", "fix"), [(nx.DiGraph(nx.path_graph(3)), "G.to_undirected()"), (nx.MultiGraph(nx.path_graph(3)), "")]
)
def test_directed_and_multi_graphs_are_refused_with_the_conversion(graph, fix):
    fix = re.escape(fix or "networkx.Graph(G)")
    with pytest.raises(
        ValueError, match=rf"graph must be an undirected networkx.Graph, got a {type(graph).__name__}.*{fix}"
    ):
        DecoTeam(QDeco, lambda: TinyTeamEnv(), graph, **SMALL)


@pytest.mark.parametrize("n_episodes", [0, -1])
def test_evaluate_refuses_no_episodes(tiny_team, n_episodes):
    with pytest.raises(ValueError, match=rf"n_episodes must be an integer >= 1 .*got {n_episodes}"):
        tiny_team.evaluate(n_episodes=n_episodes)


def test_a_factory_of_a_batched_env_is_refused_with_the_form_to_use():
    from sb3_deco_envs.spread_vec import VectorSpread

    # Each of n_envs copies would itself be 8 copies: training crashed mid-rollout on a shape error.
    with pytest.raises(ValueError, match=r"factory made a batched env \(VectorSpread with num_envs=8\).*not a factory"):
        DecoTeam(QDeco, lambda: VectorSpread(num_envs=8), nx.cycle_graph(4), n_envs=8)
