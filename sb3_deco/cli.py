"""``sb3-deco``: train, resume, evaluate, render and plot networked teams from the command line, RL-Zoo-like.

::

    sb3-deco train --algo qdeco --env spread --graph ring --timesteps 500000 [--hyperparams file.yaml] \\
        [--seed 0] [--n-envs 8] [-f logs/] [--env-kwargs continuous_actions:True reward_mode:nearest]
    sb3-deco resume logs/qdeco_spread_1 [--timesteps 1000000]
    sb3-deco tune --algo qdeco --env spread --trials 20 --timesteps 50000 --seeds 2 --storage qdeco.db --out qdeco.yml
    sb3-deco evaluate logs/qdeco_spread_1 --episodes 100 [--seed 0] [--env-kwargs split:eval]
    sb3-deco render logs/qdeco_spread_1 --out episode.gif
    sb3-deco plot logs/qdeco_spread_1 logs/qdeco_spread_2 --out curves.png

``train`` writes a run folder ``<log folder>/<algo>_<env>_<n>/`` (``<env>``: the registered name, or the env's module,
e.g. ``qdeco_simple_reference_v3_1`` for ``mpe2.simple_reference_v3:parallel_env``): ``config.yml`` (what was run),
``team/`` (the final team), ``checkpoints/`` (crash-safe, every ``--save-freq`` steps and on Ctrl-C), ``best/`` and
``eval/`` (with ``--eval-freq``), and ``team.monitor.csv``. ``resume`` continues a run from its latest checkpoint; the
other commands take a run folder, or any team folder inside one. Every argument is checked, and the env built once,
before the run folder is created: a bad one gives a one-line error naming it, exit code 2, and no run folder.

The commands live in :mod:`sb3_deco.cli_train`, :mod:`sb3_deco.cli_tune` and :mod:`sb3_deco.cli_report`, what they
resolve (env, graph, hyperparameters, run folders) in :mod:`sb3_deco.cli_setup`, and the argument checks in
:mod:`sb3_deco.cli_checks`.
"""

from __future__ import annotations

import argparse
import sys
import typing
import warnings
from collections.abc import Sequence

from sb3_deco.cli_checks import CLIError, non_negative_int, positive_float, positive_int
from sb3_deco.cli_report import cmd_evaluate, cmd_plot, cmd_render
from sb3_deco.cli_setup import ALGOS, ENVS, GRAPHS, load_hyperparams, make_graph, one_line, resolve_env
from sb3_deco.cli_train import TrainingInterrupted, cmd_resume, cmd_train
from sb3_deco.cli_tune import add_tune_parser

__all__ = ["CLIError", "build_parser", "load_hyperparams", "main", "make_graph", "resolve_env"]


class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors on one line (no usage block): ``sb3-deco train: error: argument ...``."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def _training_options(parser: argparse.ArgumentParser) -> None:
    """The options ``train`` and ``resume`` share."""
    parser.add_argument("--progress-bar", action="store_true")
    parser.add_argument("--verbose", type=int, default=1)


def _team_options(parser: argparse.ArgumentParser) -> None:
    """The options that choose the team: ``train``'s and ``tune``'s."""
    parser.add_argument("--algo", default="qdeco", help=f"one of {sorted(ALGOS)}")
    parser.add_argument(
        "--env", default="spread", help=f"{sorted(ENVS)} or module:factory (the working folder is on the path)"
    )
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="env keywords, e.g. N:3")
    parser.add_argument(
        "--graph", default="ring", help=f"{list(GRAPHS)}, module:function (of the env) or an edge-list / GraphML file"
    )
    parser.add_argument("--graph-seed", type=int, default=0, help="seed of --graph random")
    parser.add_argument("--hyperparams", help="a YAML file (algorithm -> keywords); the shipped one by default")
    parser.add_argument("--hyperparams-override", "-params", nargs="*", metavar="KEY:VALUE", help="override keys")
    parser.add_argument("--n-envs", type=positive_int)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="sb3-deco", description="Train, evaluate, render and plot networked sb3_deco teams (RL-Zoo-like)."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a team and save it in a new run folder")
    _team_options(train)
    train.add_argument("--timesteps", type=positive_int, default=500_000, help="joint env steps (>= 1)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("-f", "--log-folder", default="logs")
    train.add_argument("--save-freq", type=positive_int, default=100_000, help="joint steps between team checkpoints")
    train.add_argument(
        "--eval-freq", type=non_negative_int, default=0, help="joint steps between evaluations (0: none)"
    )
    train.add_argument("--eval-episodes", type=positive_int, default=20)
    train.add_argument("--eval-seed", type=int, default=10_000)
    train.add_argument("--tensorboard", action="store_true", help="log to <run>/tb")
    _training_options(train)
    train.set_defaults(func=cmd_train)

    resume = sub.add_parser("resume", help="continue a run from its latest checkpoint (after Ctrl-C or a crash)")
    resume.add_argument("path", help="the run folder")
    resume.add_argument("--timesteps", type=positive_int, help="the run's new total of joint steps (default: its own)")
    _training_options(resume)
    resume.set_defaults(func=cmd_resume)

    add_tune_parser(sub, _team_options)

    evaluate = sub.add_parser("evaluate", help="team return (and Spread's score, landmarks, collisions) vs random")
    evaluate.add_argument("path", help="a run folder, or a team/checkpoint folder inside one")
    evaluate.add_argument("--episodes", type=positive_int, default=100)
    evaluate.add_argument("--seed", type=int, default=10_000, help="episode k is reset with seed + k")
    evaluate.add_argument("--stochastic", action="store_true", help="sample actions instead of the modes")
    evaluate.add_argument("--json", help="also write the numbers to this file")
    evaluate.add_argument(
        "--env-kwargs", nargs="*", metavar="KEY:VALUE", help="env keywords over the run's own, e.g. split:eval"
    )
    evaluate.set_defaults(func=cmd_evaluate)

    render = sub.add_parser("render", help="an episode rendered into a GIF")
    render.add_argument("path")
    render.add_argument("--out", default="episode.gif", help="an animated .gif, .png or .webp")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--max-steps", type=non_negative_int, default=200)
    render.add_argument("--fps", type=positive_float, default=10.0)
    render.add_argument("--stochastic", action="store_true")
    render.set_defaults(func=cmd_render)

    plot = sub.add_parser("plot", help="learning curves from team monitor CSVs, mean ± std over runs of one name")
    plot.add_argument("logdirs", nargs="+")
    plot.add_argument("--out", default="curves.png")
    plot.add_argument("--bins", type=positive_int, default=20)
    plot.set_defaults(func=cmd_plot)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    :return: the exit status: 0, 2 for a bad command line (one line on stderr says what to change), or 130 for
        training stopped by Ctrl-C (one line says where the checkpoint is and the command that resumes)
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse printed the error (2) or the help (0)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        with warnings.catch_warnings():
            # Python hides DeprecationWarnings outside __main__: show this package's (old hyperparameter files).
            warnings.filterwarnings("default", category=DeprecationWarning, module=r"sb3_deco\b")
            args.func(args)
    except (CLIError, FileNotFoundError) as exc:
        print(f"sb3-deco {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except TrainingInterrupted as exc:
        print(f"sb3-deco {args.command}: {exc}", file=sys.stderr)
        return 130  # the shell's code for a process ended by SIGINT
    return 0


if __name__ == "__main__":
    sys.exit(main())
