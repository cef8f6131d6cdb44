"""``sb3-deco tune``: a hyperparameter search (:mod:`sb3_deco.tuning`) whose best trial is written as the YAML file
``sb3-deco train --hyperparams`` reads.

The env, graph and starting hyperparameters are chosen as for ``train`` (the shipped file of a registered env, or
``--hyperparams``, with ``-params`` on top); the search varies the keys of its search space and keeps the others.
Every argument is checked before the first trial, and the output folder must exist, so that a search that runs for
hours cannot fail at its end.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from typing import Any

from sb3_deco.cli_checks import CLIError
from sb3_deco.cli_train import prepare_team
from sb3_deco.tuning import TuneSettings, best_hyperparams, require_optuna, tune, write_hyperparams


def add_tune_parser(sub: Any, team_options: Callable[[argparse.ArgumentParser], None]) -> None:
    """The ``tune`` sub-command's options (``team_options`` adds ``--env``, ``--algo``... as for ``train``)."""
    tune_parser = sub.add_parser("tune", help="search hyperparameters (Optuna: TPE, median pruner); write train's YAML")
    team_options(tune_parser)
    tune_parser.add_argument("--verbose", type=int, default=1, help="1: a line per trial")
    tune_parser.add_argument("--trials", type=int, default=20, help="trials to run now (added to a resumed search)")
    tune_parser.add_argument("--timesteps", type=int, default=50_000, help="joint env steps per seed of a trial")
    tune_parser.add_argument("--seeds", type=int, default=2, help="training seeds per trial (0, 1, ...)")
    tune_parser.add_argument("--evaluations", type=int, default=4, help="evaluations per trial, for the pruner")
    tune_parser.add_argument("--eval-episodes", type=int, default=20)
    tune_parser.add_argument("--eval-seed", type=int, default=10_000, help="episode k is reset with eval_seed + k")
    tune_parser.add_argument("--sampler-seed", type=int, default=0)
    tune_parser.add_argument("--startup-trials", type=int, default=5, help="random trials before TPE and pruning")
    tune_parser.add_argument("--storage", help="a file (.db: SQLite, .log: journal) or URL; the same one resumes")
    tune_parser.add_argument("--study-name", help="the search's name in --storage (default: ALGO_ENV)")
    tune_parser.add_argument("--out", default="tuned.yml", help="the YAML file of the best hyperparameters")
    tune_parser.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> str:
    try:
        require_optuna()
        settings = TuneSettings(
            n_trials=args.trials,
            timesteps=args.timesteps,
            seeds=args.seeds,
            n_evaluations=args.evaluations,
            eval_episodes=args.eval_episodes,
            eval_seed=args.eval_seed,
            sampler_seed=args.sampler_seed,
            n_startup_trials=args.startup_trials,
        )
    except (ImportError, ValueError) as exc:
        raise CLIError(str(exc)) from exc
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise CLIError(f"argument --out: the folder {folder!r} does not exist; create it or pass another --out")
    setup = prepare_team(args)
    name = args.study_name or f"{args.algo}_{args.env.replace(':', '_').replace('.', '_')}"
    study = tune(
        setup.algo_class,
        setup.env_fn(),
        setup.graph,
        setup.params,
        settings,
        storage=args.storage,
        study_name=name,
        verbose=args.verbose,
    )
    params = {**best_hyperparams(study, setup.algo_class, setup.params), "env_kwargs": setup.env_kwargs}
    finished = [t for t in study.trials if t.state.name == "COMPLETE"]  # a pruned trial keeps its last report
    comment = (
        f"sb3-deco tune --algo {args.algo} --env {args.env}: best of {len(finished)} finished trials "
        f"({len(study.trials)} in study {name!r}), {settings.timesteps} joint steps x {settings.seeds} seeds each, "
        f"team return {study.best_value:.3f} on {settings.eval_episodes} episodes from reset seed {settings.eval_seed}"
    )
    write_hyperparams(args.out, args.algo, params, comment)
    print(f"{comment}; wrote {args.out}")
    return args.out
