"""The configs a user passes (``TeamConfig``, ``ConsensusConfig``), the flat keywords they replace, and the CLI's
sections of them."""

import dataclasses
import warnings

import networkx as nx
import pytest
import torch as th
import yaml

from sb3_deco import ConsensusConfig, DecoTeam, EstimatorConfig, QDeco, TeamConfig
from sb3_deco.cli import main
from sb3_deco.cli_setup import nest_hyperparams
from tests.conftest import TinyTeamEnv, make_team

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SMALL = dict(n_steps=8, batch_size=16, n_epochs=1, estimator={"batch_size": 16, "epochs": 1})


def parameters(team: DecoTeam) -> list[th.Tensor]:
    return [p.detach().clone() for m in team.models.values() for p in m.policy.parameters()]


def deprecations(record: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, DeprecationWarning)]


def test_configs_dicts_and_the_old_flat_keywords_build_the_same_team():
    mixing = {"rounds": 3, "edge_drop_prob": 0.2}
    spellings = [
        dict(
            config=TeamConfig(n_envs=2, seed=3, torch_threads=None, memory_limit=None),
            consensus=ConsensusConfig(**mixing),
        ),
        dict(n_envs=2, seed=3, config={"torch_threads": None, "memory_limit": None}, consensus=mixing),
        dict(n_envs=2, seed=3, torch_threads=None, memory_limit=None, consensus_kwargs=mixing),
    ]
    teams, runs = [], []
    for kwargs in spellings:
        # Each built and trained in turn: the teams draw from the global streams, which the seed resets.
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            team = make_team(**kwargs, **SMALL)
        teams.append(team)
        runs.append(parameters(team.learn(32)))
        if "consensus_kwargs" not in kwargs:
            assert not deprecations(record)
    # One warning for the old call, naming the new spelling, attributed to the caller's line.
    [message] = deprecations(record)
    assert "config=TeamConfig(torch_threads=..., memory_limit=...)" in message, message
    assert "consensus=ConsensusConfig(rounds=..., edge_drop_prob=...)" in message, message
    assert record[0].filename.endswith("conftest.py")  # make_team's DecoTeam call
    for team, run in zip(teams, runs, strict=True):
        assert team.config == teams[0].config and team.consensus.config() == teams[0].consensus.config()
        assert team.consensus.rounds == 3 and team.torch_threads is None and team.n_envs == 2
        assert all(th.equal(a, b) for a, b in zip(runs[0], run, strict=True))


def test_the_default_configs_train():
    team = DecoTeam(
        QDeco,
        TinyTeamEnv,
        nx.path_graph(3),
        config=TeamConfig(),
        consensus=ConsensusConfig(),
        estimator=EstimatorConfig(),
        n_steps=8,
        batch_size=8,
    )
    assert team.learn(16).num_timesteps == 16
    defaults = dataclasses.asdict(EstimatorConfig())
    for model in team.models.values():  # the team draws each estimator's seed; every other field is the default
        assert dataclasses.asdict(model.estimator.config) == defaults | {"seed": model.estimator.config.seed}


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(n_envs=2, config={"n_envs": 2}), ValueError, r"n_envs=2 and config's n_envs=2 both set n_envs"),
        (
            dict(torch_threads=2, config=TeamConfig(torch_threads=None)),
            ValueError,
            r"torch_threads=2 and config's torch_threads=None",
        ),
        (
            dict(consensus_kwargs={"rounds": 2}, consensus={"rounds": 3}),
            ValueError,
            r"consensus_kwargs and consensus both",
        ),
        (dict(config={"n_env": 2}), ValueError, r"config has no option\(s\) \['n_env'\]; TeamConfig's options are"),
        (dict(consensus={"round": 2}), ValueError, r"consensus has no option\(s\) \['round'\]; ConsensusConfig's"),
        (
            dict(config=[("n_envs", 2)]),
            TypeError,
            r"config must be a TeamConfig, a dict of its options or None, got list",
        ),
        (dict(config={"rng_streams": "shared"}), ValueError, r"rng_streams must be one of"),
    ],
)
def test_a_keyword_given_twice_or_a_wrong_option_is_refused_naming_it(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_team(**SMALL, **kwargs)


def test_load_takes_configs_of_further_training_and_refuses_what_defines_the_team(tmp_path):
    make_team(n_envs=2, seed=3, config={"rng_streams": "agent"}, **SMALL).learn(16).save(str(tmp_path / "t"))
    loaded = DecoTeam.load(
        str(tmp_path / "t"),
        TinyTeamEnv,
        config=TeamConfig(torch_threads=None, memory_limit=2.0),
        consensus={"rounds": 4},
    )
    assert (loaded.torch_threads, loaded.memory_limit, loaded.consensus.rounds) == (None, 2.0, 4)
    assert (loaded.rng_streams, loaded.seed, loaded.n_envs) == ("agent", 3, 2)  # from team.json
    assert loaded.consensus.edge_drop_prob == 0.0 and loaded.consensus.seed == 3
    with pytest.raises(ValueError, match=r"DecoTeam.load: \['seed', 'rng_streams'\] are recorded in team.json"):
        DecoTeam.load(str(tmp_path / "t"), TinyTeamEnv, config={"seed": 1, "rng_streams": "global"})
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        old = DecoTeam.load(str(tmp_path / "t"), TinyTeamEnv, torch_threads=None, memory_limit=2.0)
    [message] = deprecations(record)
    assert message.startswith("DecoTeam.load(torch_threads=..., memory_limit=...) is deprecated: pass config=")
    assert old.config == loaded.config
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['n_env'\]"):
        DecoTeam.load(str(tmp_path / "t"), TinyTeamEnv, n_env=2)


def test_an_old_flat_hyperparameter_file_is_nested_with_one_warning():
    flat = {"n_steps": 8, "torch_threads": 2, "stack_agents": False, "consensus_kwargs": {"rounds": 3}}
    with pytest.warns(DeprecationWarning) as record:
        nested = nest_hyperparams(flat, "--hyperparams (old.yml)")
    assert len(record) == 1
    assert str(record[0].message) == (
        "--hyperparams (old.yml): the flat keys ['torch_threads', 'stack_agents', 'consensus_kwargs'] are deprecated: "
        "put torch_threads under team: and stack_agents under team: and consensus_kwargs' keys under consensus:"
    )
    assert nested == {"n_steps": 8, "team": {"torch_threads": 2, "stack_agents": False}, "consensus": {"rounds": 3}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert nest_hyperparams(nested, "x") == nested
        assert nest_hyperparams({"team": {"n_envs": 2}}, "x") == {"n_envs": 2}  # where --n-envs sets it


def test_train_reads_sections_and_old_flat_files_alike(tmp_path):
    common = {"n_envs": 2, "n_steps": 8, "batch_size": 16, "n_epochs": 1, "env_kwargs": {"n_agents": 3}}
    files = {
        "new": {"qdeco": {**common, "team": {"torch_threads": 1}, "consensus": {"rounds": 2}}},
        "old": {"qdeco": {**common, "torch_threads": 1, "consensus_kwargs": {"rounds": 2}}},
    }
    recorded = {}
    for name, table in files.items():
        path = tmp_path / f"{name}.yml"
        path.write_text(yaml.safe_dump(table))
        args = ["train", "--algo", "qdeco", "--env", "tests.conftest:TinyTeamEnv", "--timesteps", "16"]
        args += ["--hyperparams", str(path), "-f", str(tmp_path / name), "--verbose", "0", "--save-freq", "16"]
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            assert main(args) == 0
        assert len(deprecations(record)) == (name == "old"), deprecations(record)
        [run] = (tmp_path / name).iterdir()
        recorded[name] = yaml.safe_load((run / "config.yml").read_text())["hyperparams"]
    assert recorded["old"] == recorded["new"]
    assert recorded["new"]["team"] == {"torch_threads": 1} and recorded["new"]["consensus"] == {"rounds": 2}
