"""Bad input fails before training with a message that names the problem and says what to do."""

import io
import shutil
import zipfile

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_deco import DecoTeam, QDecentral, QDeco, VDeco
from sb3_deco.common.base_algorithm import TrainingDivergedError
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
    with pytest.raises(
        TrainingDivergedError, match=r"agent_\d's reward estimator diverged.*estimator_learning_rate.*torch.optim.Adam"
    ):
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


def test_a_factory_of_a_batched_env_is_refused_with_the_form_to_use():
    from sb3_deco_envs.spread_vec import VectorSpread

    # Each of n_envs copies would itself be 8 copies: training crashed mid-rollout on a shape error.
    with pytest.raises(ValueError, match=r"factory made a batched env \(VectorSpread with num_envs=8\).*not a factory"):
        DecoTeam(QDeco, lambda: VectorSpread(num_envs=8), nx.cycle_graph(4), n_envs=8)
