"""``sb3_deco.tuning``: a search runs end to end at a tiny budget, reports each evaluation to the pruner, resumes
from its storage, and writes the YAML that ``sb3-deco train --hyperparams`` reads."""

from __future__ import annotations

import networkx as nx
import optuna
import pytest
import yaml

from sb3_deco import QDeco, QIndependent
from sb3_deco.tuning import (
    TuneSettings,
    best_hyperparams,
    merge_hyperparams,
    sample_hyperparams,
    team_env,
    tune,
    write_hyperparams,
)
from tests.conftest import TinyTeamEnv

pytestmark = pytest.mark.usefixtures("one_torch_thread")
BASE = dict(n_envs=2, n_steps=8, batch_size=16, estimator_batch_size=16, consensus={"rounds": 3, "fit_blocks": 1})
TINY = TuneSettings(n_trials=1, timesteps=32, seeds=2, n_evaluations=2, eval_episodes=2, n_startup_trials=1)


def test_a_search_runs_resumes_from_its_storage_and_writes_train_hyperparams(tmp_path):
    storage = str(tmp_path / "search.db")
    study = tune(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), BASE, TINY, storage=storage, study_name="tiny")
    assert len(study.trials) == 1
    assert {"learning_rate", "estimator_learning_rate", "consensus_rounds"} <= set(study.trials[0].params)
    # Every evaluation is reported to the pruner, and the score is the last one.
    for trial in study.trials:
        assert sorted(trial.intermediate_values) == [0, 1]
        assert trial.value == trial.intermediate_values[1]
    # A second call on the same storage adds its trials to the first call's.
    one_more = TuneSettings(n_trials=1, timesteps=16, seeds=1, n_evaluations=1, eval_episodes=1, n_startup_trials=5)
    again = tune(QDeco, lambda: TinyTeamEnv(), nx.path_graph(3), BASE, one_more, storage=storage, study_name="tiny")
    assert len(again.trials) == 2
    assert again.trials[1].params != again.trials[0].params  # the resumed search drew a new point
    params = best_hyperparams(again, QDeco, BASE)
    assert params["consensus"] == {"rounds": again.best_trial.params["consensus_rounds"], "fit_blocks": 1}
    assert params["learning_rate"] == again.best_trial.params["learning_rate"]
    path = tmp_path / "best.yml"
    write_hyperparams(str(path), "qdeco", params, comment="tuned at a tiny budget")
    assert yaml.safe_load(path.read_text()) == {"qdeco": params}


def test_the_search_space_is_the_same_for_every_learner_plus_the_estimators():
    trial = optuna.trial.FixedTrial(
        {"learning_rate": 1e-4, "critic_learning_rate": 1e-3, "n_epochs": 4, "ent_coef": 0.01, "gae_lambda": 0.95,
         "estimator_learning_rate": 0.1, "estimator_epochs": 8, "consensus_rounds": 20}
    )  # fmt: skip
    independent, deco = sample_hyperparams(trial, QIndependent), sample_hyperparams(trial, QDeco)
    assert set(independent) == {"learning_rate", "critic_learning_rate", "n_epochs", "ent_coef", "gae_lambda"}
    assert set(deco) == set(independent) | {"estimator_learning_rate", "estimator_epochs", "consensus"}
    assert merge_hyperparams(BASE, deco)["consensus"] == {"rounds": 20, "fit_blocks": 1}


@pytest.mark.parametrize("bad", [dict(n_trials=0), dict(timesteps=-1), dict(seeds=1.5), dict(n_evaluations=64)])
def test_settings_are_checked(bad):
    with pytest.raises(ValueError, match="must"):
        TuneSettings(**{**dict(timesteps=32), **bad})


def test_each_team_gets_its_own_batched_env_or_the_factory():
    from sb3_deco_envs.spread_vec import VectorSpread

    first, second = team_env(lambda: VectorSpread(num_envs=2)), team_env(lambda: VectorSpread(num_envs=2))
    assert isinstance(first, VectorSpread) and first is not second

    def factory():
        return TinyTeamEnv()

    assert team_env(factory) is factory


def test_the_consensus_rounds_are_never_fewer_than_the_fit_blocks():
    # Every fit block is followed by a mixing round: a sampled count below fit_blocks would refuse to build.
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    base = {"consensus": {"rounds": 40, "fit_blocks": 32}}
    rounds = [sample_hyperparams(study.ask(), QDeco, base)["consensus"]["rounds"] for _ in range(50)]
    assert min(rounds) >= 32 and max(rounds) <= 91 and len(set(rounds)) > 10
    assert sample_hyperparams(study.ask(), QDeco)["consensus"]["rounds"] >= 1
