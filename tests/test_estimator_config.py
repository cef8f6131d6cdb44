"""The reward estimator as an object, configured by ``EstimatorConfig``; the former flat keywords still work."""

import inspect
import json
import os
import warnings
import zipfile

import networkx as nx
import pytest
import torch as th

from sb3_deco import DecoTeam, EstimatorConfig, QDeco, VDeco
from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.estimation.estimator import Estimator
from sb3_deco.common.team.fits import fit_stacked
from tests.conftest import TinyTeamEnv
from tests.data.make_saved_teams import env_factory

SAVED = os.path.join(os.path.dirname(__file__), "data", "saved_teams")
with open(os.path.join(SAVED, "expected.json")) as f:
    EXPECTED = json.load(f)

SMALL = dict(n_steps=8, n_envs=2, batch_size=16, n_epochs=1)
FLAT = dict(estimator_learning_rate=0.07, estimator_epochs=2, estimator_buffer_size=40, mu_learning_rate=0.2)
CONFIG = EstimatorConfig(learning_rate=0.07, epochs=2, buffer_size=40, mu_learning_rate=0.2, batch_size=8)


def make_team(algo=QDeco, **kwargs):
    return DecoTeam(algo, lambda: TinyTeamEnv(), nx.path_graph(3), seed=1, **SMALL, **kwargs)


def parameters(team):
    out = []
    for model in team.models.values():
        out += [p.detach().clone() for p in model.policy.parameters()]
        out += [model.estimator.consensus_vector(), th.tensor([model.mu])]
    return out


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"learning_rate": -1.0}, r"EstimatorConfig.learning_rate must be a number >= 0"),
        ({"epochs": -1}, r"EstimatorConfig.epochs must be an integer >= 0"),
        ({"batch_size": 0}, r"EstimatorConfig.batch_size must be an integer >= 1"),
        ({"buffer_size": -5}, r"EstimatorConfig.buffer_size must be an integer >= 0"),
        ({"max_grad_norm": 0.0}, r"EstimatorConfig.max_grad_norm must be a number > 0"),
        ({"step": "adam"}, r"EstimatorConfig.step must be one of"),
        ({"architecture": "transformer"}, r"EstimatorConfig.architecture .* must be one of"),
        ({"net_arch": [64, 0]}, r"EstimatorConfig.net_arch must be a list of positive layer sizes"),
        ({"mu_source": "team"}, r"EstimatorConfig.mu_source must be one of"),
        ({"neighbours": [1], "architecture": "pooled"}, r"EstimatorConfig.neighbours needs the 'mlp' estimator"),
    ],
)
def test_each_field_is_checked_by_name(fields, message):
    with pytest.raises(ValueError, match=message) as info:
        EstimatorConfig(**fields)
    assert "\n" not in str(info.value)


def test_a_dict_is_a_config_and_an_unknown_key_is_refused():
    assert EstimatorConfig.make({"epochs": 3}) == EstimatorConfig(epochs=3)
    with pytest.raises(ValueError, match=r"estimator= has no field\(s\) \['epoch'\]"):
        EstimatorConfig.make({"epoch": 3})


def test_the_flat_keywords_warn_once_and_train_the_same_team(one_torch_thread):
    def trained(**kwargs):
        team = make_team(**kwargs)  # a team seeds the global streams: build and train each in turn
        team.learn(48)
        return team.models["agent_1"].estimator_config, parameters(team)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        flat_config, flat = trained(**FLAT, estimator_batch_size=8)
    deprecations = [w for w in caught if issubclass(w.category, DeprecationWarning)]
    assert len(deprecations) == 1, [str(w.message) for w in deprecations]
    text = str(deprecations[0].message)
    assert "estimator_learning_rate=" in text and "estimator=EstimatorConfig(learning_rate=..." in text
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        config, by_config = trained(estimator=CONFIG)
        _, by_dict = trained(estimator=CONFIG.to_dict())
    assert flat_config == config
    for a, b, c in zip(flat, by_config, by_dict, strict=True):
        assert th.equal(a, b) and th.equal(a, c)


def test_a_field_set_both_ways_is_refused_and_others_merge():
    with pytest.raises(ValueError, match=r"\['epochs'\] set both by estimator= and by deprecated flat keywords"):
        make_team(estimator={"epochs": 2}, estimator_epochs=3)
    with pytest.raises(ValueError, match=r"\['learning_rate'\] set both"):
        make_team(estimator=EstimatorConfig(learning_rate=0.2), estimator_learning_rate=0.1)
    team = make_team(estimator={"epochs": 2}, estimator_buffer_size=16)
    config = team.models["agent_0"].estimator_config
    assert (config.epochs, config.buffer_size) == (2, 16)


def test_the_learner_takes_at_most_thirty_parameters():
    assert len(inspect.signature(DecoOnPolicyAlgorithm.__init__).parameters) <= 30


def test_the_learners_own_tensorboard_log_is_deprecated_for_the_teams():
    # A team points every learner's logger, so the learner's keyword left its signature (kept, with a warning).
    with pytest.warns(DeprecationWarning, match=r"tensorboard_log= is deprecated.*DecoTeam\(\.\.\., tensorboard_log="):
        model = QDeco("MlpPolicy", None, tensorboard_log="runs", _init_setup_model=False)
    assert model.tensorboard_log == "runs"
    assert "tensorboard_log" not in inspect.signature(DecoOnPolicyAlgorithm.__init__).parameters


def test_a_save_records_the_config_as_plain_data_and_a_safe_load_reads_it(tmp_path, one_torch_thread):
    team = make_team(VDeco, estimator=CONFIG)
    team.learn(16)
    team.save(tmp_path / "team")
    with zipfile.ZipFile(tmp_path / "team" / "agent_0.zip") as archive:
        data = json.loads(archive.read("data"))
    saved = data["estimator_config"]
    assert ":serialized:" not in saved, "the default config must be JSON, which a safe load reads"
    assert saved["learning_rate"] == 0.07 and saved["activation_fn"] == "torch.nn.modules.activation:ReLU"
    assert not any(key.startswith("estimator_") and key != "estimator_config" for key in data)
    loaded = DecoTeam.load(tmp_path / "team", env=lambda: TinyTeamEnv(), safe=True)
    for agent, model in team.models.items():
        copy = loaded.models[agent]
        assert copy.estimator_config == model.estimator_config
        assert th.equal(copy.estimator.consensus_vector(), model.estimator.consensus_vector())
        assert th.equal(copy.truncated.consensus_vector(), model.truncated.consensus_vector())


def test_a_team_saved_with_the_flat_options_reads_them_into_its_config():
    folder = os.path.join(SAVED, "qdeco_discrete")
    with zipfile.ZipFile(os.path.join(folder, "agent_0.zip")) as archive:
        data = json.loads(archive.read("data"))
    assert "estimator_config" not in data  # saved before the config existed
    env = env_factory(EXPECTED["qdeco_discrete"]["env_kwargs"])
    config = DecoTeam.load(folder, env, safe=True).models["agent_0"].estimator_config
    assert config.learning_rate == data["estimator_learning_rate"] and config.seed == data["estimator_seed"]
    assert (config.epochs, config.buffer_size) == (data["estimator_epochs"], data["estimator_buffer_size"])


class CountingEstimator(Estimator):
    """An estimator kind of its own: it counts its fits."""

    fits = 0

    def fit(self, inputs, targets, n_samples):
        CountingEstimator.fits += 1
        return super().fit(inputs, targets, n_samples)


class CountingQDeco(QDeco):
    estimator_class = CountingEstimator


def test_a_new_estimator_kind_is_a_subclass(one_torch_thread):
    CountingEstimator.fits = 0
    team = make_team(CountingQDeco, stack_agents=False)
    assert all(type(m.estimator) is CountingEstimator for m in team.models.values())
    team.learn(16)  # one rollout of 8 steps x 2 envs
    assert CountingEstimator.fits == len(team.models)


def test_the_stacked_fit_takes_the_estimator_objects(one_torch_thread):
    team = make_team()
    team.learn(16)
    estimators = [m.estimator for m in team.models.values()]
    data = [(th.randn(32, e.input_dim), th.randn(32), 64) for e in estimators]
    alone = [Estimator(e.config, e.state_dim, e.action_spaces, e.agent_index, 0, e.device) for e in estimators]
    for copy, estimator in zip(alone, estimators, strict=True):
        copy.load_consensus_vector(estimator.consensus_vector())
    th.manual_seed(5)
    stacked = fit_stacked(estimators, data)
    th.manual_seed(5)
    one_by_one = [e.fit(*fit) for e, fit in zip(alone, data, strict=True)]
    assert stacked == pytest.approx(one_by_one, rel=1e-5)
    for copy, estimator in zip(alone, estimators, strict=True):
        th.testing.assert_close(copy.consensus_vector(), estimator.consensus_vector(), rtol=1e-5, atol=3e-6)
