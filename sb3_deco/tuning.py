"""Hyperparameter search for a team, with the RL Zoo's habits: Optuna's TPE sampler, a median pruner, a fixed
budget of joint steps and of training seeds per trial, evaluations on fixed reset seeds, and a storage file that a
search resumes from.

Every learner of a comparison is tuned with the same :class:`TuneSettings` over the same search space
(:func:`sample_hyperparams`): the PPO step sizes, epochs, entropy coefficient and GAE λ for every learner, and for
learners with a reward estimator also its step size, its epochs and the consensus rounds. The best trial's values,
merged into the hyperparameters the search started from, are written as the YAML file ``sb3-deco train
--hyperparams`` reads (:func:`write_hyperparams`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
import yaml

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.team.config import team_keywords
from sb3_deco.common.team.team import DecoTeam
from sb3_deco.common.vec_env.batched import is_batched_env

optuna: Any
try:
    import optuna
except ImportError:  # pragma: no cover - the message says how to install it
    optuna = None

#: GAE λ values tried (the RL Zoo's PPO grid).
GAE_LAMBDAS = (0.8, 0.9, 0.92, 0.95, 0.98, 0.99, 1.0)
#: Epochs per rollout tried.
N_EPOCHS = (1, 2, 4, 8, 10)


@dataclass
class TuneSettings:
    """
    The budget of a search, the same for every learner of a comparison.

    :param n_trials: trials to run in this call (a resumed search adds them to those in the storage)
    :param timesteps: joint env steps each seed of a trial trains for
    :param seeds: training seeds per trial; a trial's score is the mean over them
    :param n_evaluations: evaluations per trial, evenly spaced; the pruner compares trials at each
    :param eval_episodes: episodes per evaluation, reset with ``eval_seed + k``: the same for every trial
    :param eval_seed: the evaluation's first reset seed
    :param sampler_seed: the TPE sampler's seed
    :param n_startup_trials: trials sampled at random before TPE starts, and before the pruner prunes any
    """

    n_trials: int = 20
    timesteps: int = 50_000
    seeds: int = 2
    n_evaluations: int = 4
    eval_episodes: int = 20
    eval_seed: int = 10_000
    sampler_seed: int = 0
    n_startup_trials: int = 5

    def __post_init__(self) -> None:
        for name in ("n_trials", "timesteps", "seeds", "n_evaluations", "eval_episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.n_evaluations > self.timesteps:
            raise ValueError(f"n_evaluations ({self.n_evaluations}) must not exceed timesteps ({self.timesteps})")


def require_optuna() -> Any:
    """:return: the ``optuna`` module :raises ImportError: with the install command where it is missing"""
    if optuna is None:
        raise ImportError("tuning needs Optuna: pip install 'sb3_deco[tune]' (or pip install optuna)")
    return optuna


def sample_hyperparams(
    trial: Any, algo_class: type[DecoOnPolicyAlgorithm], base: dict[str, Any] | None = None
) -> dict[str, Any]:
    """
    The search space: the same for every learner, plus the estimator's and consensus's options for learners that
    have them.

    :param trial: an ``optuna.Trial``
    :param algo_class: the learner being tuned
    :param base: the hyperparameters the search starts from; the consensus rounds start at its ``fit_blocks``
    :return: keyword arguments for :class:`~sb3_deco.DecoTeam` (the ``consensus`` section where sampled)
    """
    params: dict[str, Any] = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
        "critic_learning_rate": trial.suggest_float("critic_learning_rate", 1e-4, 1e-2, log=True),
        "n_epochs": trial.suggest_categorical("n_epochs", N_EPOCHS),
        "ent_coef": trial.suggest_float("ent_coef", 1e-5, 0.05, log=True),
        "gae_lambda": trial.suggest_categorical("gae_lambda", GAE_LAMBDAS),
    }
    if algo_class.uses_reward_estimator or "estimator" in algo_class.consensus_on:
        params["estimator_learning_rate"] = trial.suggest_float("estimator_learning_rate", 1e-3, 0.3, log=True)
        params["estimator_epochs"] = trial.suggest_int("estimator_epochs", 1, 16)
    if algo_class.consensus_on:
        # A round follows each of the estimator's fit blocks (ConsensusManager's fit_blocks): at least that many.
        low = int(((base or {}).get("consensus") or {}).get("fit_blocks", 1))
        params["consensus"] = {"rounds": trial.suggest_int("consensus_rounds", low, low + 59)}
    return params


def merge_hyperparams(base: dict[str, Any], sampled: dict[str, Any]) -> dict[str, Any]:
    """:return: ``base`` with ``sampled`` on top; the ``consensus`` section merged key by key, not replaced"""
    merged = {**base, **sampled}
    if "consensus" in sampled:
        merged["consensus"] = {**(base.get("consensus") or {}), **sampled["consensus"]}
    return merged


def tune(
    algo_class: type[DecoOnPolicyAlgorithm],
    make_env: Callable[[], Any],
    graph: nx.Graph,
    base_params: dict[str, Any] | None = None,
    settings: TuneSettings | None = None,
    storage: str | None = None,
    study_name: str = "sb3_deco",
    verbose: int = 0,
) -> Any:
    """
    Search ``algo_class``'s hyperparameters on ``make_env``'s env.

    :param algo_class: the learner
    :param make_env: a zero-argument factory of the env: of a ParallelEnv, or of a batched env (each team of a
        trial gets its own)
    :param graph: the communication graph
    :param base_params: the team's other hyperparameters as a file gives them (``n_envs``, ``n_steps`` ..., the
        sections ``team:`` and ``consensus:``); sampled values win
    :param settings: the budget (:class:`TuneSettings`)
    :param storage: an Optuna storage URL or a path (``.db``: SQLite, ``.log``: a journal file); a search with the
        same ``study_name`` there resumes; None keeps the search in memory
    :param study_name: the study's name in ``storage``
    :param verbose: 1 prints each trial's result
    :return: the ``optuna.Study``
    """
    opt = require_optuna()
    settings = settings or TuneSettings()
    base = dict(base_params or {})
    pruner = opt.pruners.MedianPruner(n_startup_trials=settings.n_startup_trials, n_warmup_steps=1)
    study = opt.create_study(
        study_name=study_name, storage=storage_url(storage), load_if_exists=True, direction="maximize", pruner=pruner
    )
    # Seeded by the trials already there: a resumed search draws new points, and a rerun the same ones.
    study.sampler = opt.samplers.TPESampler(
        seed=settings.sampler_seed + len(study.trials), n_startup_trials=settings.n_startup_trials
    )
    chunks = np.diff(np.linspace(0, settings.timesteps, settings.n_evaluations + 1).round().astype(int))

    def objective(trial: Any) -> float:
        params = merge_hyperparams(base, sample_hyperparams(trial, algo_class, base))
        keywords = team_keywords(params)
        teams = [
            DecoTeam(algo_class, team_env(make_env), graph, seed=seed, **keywords) for seed in range(settings.seeds)
        ]
        score = -math.inf
        try:
            for step, chunk in enumerate(chunks):
                scores = []
                for team in teams:
                    team.learn(int(chunk), reset_num_timesteps=False)
                    mean, _ = team.evaluate(settings.eval_episodes, seed=settings.eval_seed)
                    scores.append(float(mean))
                score = float(np.mean(scores))
                trial.report(score, step)
                if trial.should_prune():
                    raise opt.TrialPruned()
        finally:
            for team in teams:
                team.close()
        if verbose:
            print(f"trial {trial.number}: {score:.3f} ({params})")
        return score

    study.optimize(objective, n_trials=settings.n_trials)
    return study


def team_env(make_env: Callable[[], Any]) -> Any:
    """:return: what one team is given: the batched env ``make_env`` makes (each team its own), else the factory"""
    env = make_env()
    if is_batched_env(env):
        return env
    env.close()
    return make_env


def storage_url(storage: str | None) -> Any:
    """:return: an Optuna storage for ``storage``: a URL as given, ``.log`` a journal file, any other path SQLite"""
    if storage is None or "://" in storage:
        return storage
    if storage.endswith(".log"):
        opt = require_optuna()
        return opt.storages.JournalStorage(opt.storages.journal.JournalFileBackend(storage))
    return f"sqlite:///{os.path.abspath(storage)}"


def best_hyperparams(study: Any, algo_class: type[DecoOnPolicyAlgorithm], base_params: dict[str, Any]) -> dict:
    """:return: ``base_params`` with the best trial's values on top, as :func:`tune` built that trial's team"""
    best = study.best_trial.params
    sampled: dict[str, Any] = {k: v for k, v in best.items() if k != "consensus_rounds"}
    if "consensus_rounds" in best:
        sampled["consensus"] = {"rounds": best["consensus_rounds"]}
    return merge_hyperparams(dict(base_params), sampled)


def write_hyperparams(path: str, algo_name: str, params: dict[str, Any], comment: str = "") -> None:
    """Write ``{algo_name: params}`` as a YAML file that ``sb3-deco train --hyperparams`` reads."""
    text = yaml.safe_dump({algo_name: params}, sort_keys=False)
    header = "".join(f"# {line}\n" for line in comment.splitlines())
    with open(path, "w") as f:
        f.write(header + text)
