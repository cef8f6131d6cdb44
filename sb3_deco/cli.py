"""``sb3-deco``: train, evaluate, render and plot networked teams from the command line, RL-Zoo-like.

::

    sb3-deco train --algo qdeco --env spread --graph ring --timesteps 500000 [--hyperparams file.yaml] \\
        [--seed 0] [--n-envs 8] [-f logs/] [--env-kwargs continuous_actions:True reward_mode:nearest]
    sb3-deco evaluate logs/qdeco_spread_1 --episodes 100 [--seed 0]
    sb3-deco render logs/qdeco_spread_1 --out episode.gif
    sb3-deco plot logs/qdeco_spread_1 logs/qdeco_spread_2 --out curves.png

``train`` writes a run folder ``<log folder>/<algo>_<env>_<n>/`` (``<env>``: the registered name, or the env's module,
e.g. ``qdeco_simple_reference_v3_1`` for ``mpe2.simple_reference_v3:parallel_env``): ``config.yml`` (what was run),
``team/`` (the final team), ``checkpoints/`` (crash-safe, every ``--save-freq`` steps), ``best/`` and ``eval/`` (with
``--eval-freq``), and ``team.monitor.csv``. The other commands take a run folder, or any team folder inside one.
Every argument is checked, and the env built once, before the run folder is created: a bad one gives a one-line
error naming it, exit code 2, and no run folder.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import os
import re
import sys
import typing
from collections.abc import Callable, Sequence
from importlib import resources
from typing import Any

import networkx as nx
import numpy as np
import yaml
from pettingzoo import ParallelEnv

import sb3_deco
from sb3_deco.cli_checks import (
    CLIError,
    check_animation_path,
    check_figure_path,
    check_hyperparams,
    env_short_name,
    next_run_dir,
    non_negative_int,
    parse_kwargs,
    positive_float,
    positive_int,
)
from sb3_deco.common.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.callbacks import TeamCheckpointCallback, TeamEvalCallback
from sb3_deco.common.consensus import ConsensusManager
from sb3_deco.common.env_resolution import probe_agents
from sb3_deco.common.evaluation import random_policy, run_episodes
from sb3_deco.common.persistence import TEAM_FILE, team_folder
from sb3_deco.common.team import DecoTeam
from sb3_deco.env_registry import current_module, registered_envs

ALGOS: dict[str, type[DecoOnPolicyAlgorithm]] = {
    "qdeco": sb3_deco.QDeco,
    "vdeco": sb3_deco.VDeco,
    "qcentral": sb3_deco.QCentral,
    "vcentral": sb3_deco.VCentral,
    "qdecentral": sb3_deco.QDecentral,
    "vdecentral": sb3_deco.VDecentral,
    "qindependent": sb3_deco.QIndependent,
    "vindependent": sb3_deco.VIndependent,
    "qcentral_peragent": sb3_deco.baselines.QCentralPerAgent,
}
#: Envs by name: name -> ``module:factory``, from the installed packages' ``sb3_deco.envs`` entry points.
ENVS = registered_envs()
GRAPHS = ("ring", "star", "complete", "path", "random")
CONFIG_FILE = "config.yml"
MONITOR_FILE = "team.monitor.csv"
__all__ = ["CLIError", "build_parser", "load_hyperparams", "main", "make_graph", "resolve_env"]


# ------------------------------------------------------------------ parsing helpers
def resolve_env(name: str) -> tuple[str, Callable[..., ParallelEnv]]:
    """:return: the ``module:factory`` spec and the factory, for a registered name or a ``module:factory``"""
    spec = ENVS.get(name, name)
    if ":" not in spec:
        raise CLIError(
            f"argument --env: unknown env {name!r}: use one of {sorted(ENVS)} or module:factory (a ParallelEnv factory)"
        )
    module, _, attr = spec.partition(":")
    spec = f"{current_module(module)}:{attr}"  # a run configured before a rename names the old module
    try:
        factory = getattr(importlib.import_module(current_module(module)), attr)
    except (ImportError, AttributeError) as exc:
        raise CLIError(f"argument --env: cannot load env factory {spec!r}: {exc}; check the module and name") from exc
    return spec, factory


def make_graph(kind: str, agents: Sequence[str], seed: int | None = None) -> nx.Graph:
    """
    :param kind: ``ring``, ``star``, ``complete``, ``path``, ``random`` (connected, seeded) or a file: an edge list
        (one ``u v`` pair per line, agent names or indices) or GraphML (``.graphml``)
    :param agents: the env's agents, in order
    :param seed: seed of ``random``
    """
    n = len(agents)
    if kind == "ring":
        graph = nx.cycle_graph(n) if n > 2 else nx.path_graph(n)
    elif kind == "star":
        graph = nx.star_graph(n - 1)
    elif kind == "complete":
        graph = nx.complete_graph(n)
    elif kind == "path":
        graph = nx.path_graph(n)
    elif kind == "random":
        rng = np.random.default_rng(seed)
        graph = nx.path_graph(n)  # connected; add each other edge with probability 1/2
        for u in range(n):
            for v in range(u + 2, n):
                if rng.random() < 0.5:
                    graph.add_edge(u, v)
    elif os.path.isfile(kind):
        try:
            graph = nx.read_graphml(kind) if kind.endswith(".graphml") else nx.read_edgelist(kind)
        except Exception as exc:  # networkx raises several kinds for an unreadable file
            raise CLIError(f"argument --graph: cannot read {kind!r} ({type(exc).__name__}: {exc})") from exc
        # Nodes read from files are strings: indices become ints, names stay names.
        if all(str(node).isdigit() for node in graph.nodes):
            graph = nx.relabel_nodes(graph, {node: int(node) for node in graph.nodes})
    else:
        raise CLIError(
            f"argument --graph: unknown graph {kind!r}: use one of {list(GRAPHS)} or the path of an edge list or "
            "GraphML file"
        )
    return graph


def load_hyperparams(env_name: str, algo: str, path: str | None) -> dict[str, Any]:
    """
    :return: the algorithm's entry of ``path`` (or of the shipped file for a registered env; ``default`` when the
        algorithm has none), empty for an env without a file
    """
    if path is not None:
        try:
            with open(path) as f:
                table = yaml.safe_load(f) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise CLIError(f"argument --hyperparams: cannot read {path!r}: {' '.join(str(exc).split())}") from exc
    elif env_name in ENVS and resources.files("sb3_deco.hyperparams").joinpath(f"{env_name}.yml").is_file():
        text = resources.files("sb3_deco.hyperparams").joinpath(f"{env_name}.yml").read_text()
        table = yaml.safe_load(text)
    else:
        return {}
    entry = table.get(algo, table.get("default", {})) if isinstance(table, dict) else None
    if not isinstance(entry, (dict, type(None))):
        raise CLIError(f"argument --hyperparams: {path} must map algorithm names (or default) to dicts of keywords")
    return dict(entry or {})


def find_run(path: str) -> tuple[str, dict[str, Any]]:
    """:return: the run folder holding ``config.yml`` (``path`` or a parent of it) and the config"""
    here = os.path.abspath(path)
    for _ in range(4):
        if os.path.exists(os.path.join(here, CONFIG_FILE)):
            with open(os.path.join(here, CONFIG_FILE)) as f:
                return here, yaml.safe_load(f)
        here = os.path.dirname(here)
    raise CLIError(f"no {CONFIG_FILE} in {path!r} or its parents: not a run folder written by `sb3-deco train`")


def load_run_team(path: str, render_mode: str | None = None) -> tuple[DecoTeam, Callable[[], ParallelEnv], dict]:
    """:return: the team in ``path`` (a run folder: its final team; or a team/checkpoint folder), its env factory
    and the run's config"""
    run_dir, config = find_run(path)
    _, factory = resolve_env(config["env"])
    env_kwargs = dict(config.get("env_kwargs") or {})
    if render_mode is not None:
        env_kwargs["render_mode"] = render_mode

    def make_env() -> ParallelEnv:
        return factory(**env_kwargs)

    folder = path
    if os.path.abspath(path) == run_dir:
        folder = os.path.join(run_dir, "team")
        if not os.path.exists(os.path.join(folder, TEAM_FILE)):
            folder = os.path.join(run_dir, "checkpoints")  # a run that was killed: its last checkpoint
    team = DecoTeam.load(team_folder(folder), env=make_env, n_envs=1)
    return team, make_env, config


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# ------------------------------------------------------------------ commands
def cmd_train(args: argparse.Namespace) -> str:
    # Everything is checked, the env built once and the team constructed before the run folder exists.
    if args.algo not in ALGOS:
        raise CLIError(f"argument --algo: unknown algorithm {args.algo!r}: use one of {sorted(ALGOS)}")
    algo_class = ALGOS[args.algo]
    env_spec, factory = resolve_env(args.env)
    params = load_hyperparams(args.env, args.algo, args.hyperparams)
    overrides = parse_kwargs(args.hyperparams_override, "-params/--hyperparams-override")
    params.update(overrides)
    file = f"--hyperparams ({args.hyperparams})" if args.hyperparams else f"the shipped hyperparameters of {args.env}"

    def source(key: str) -> str:
        if key == "n_envs" and args.n_envs is not None:
            return "--n-envs"
        return "-params" if key in overrides else file

    check_hyperparams(algo_class, DecoTeam, params, source)
    cli_env_kwargs = parse_kwargs(args.env_kwargs, "--env-kwargs")
    env_kwargs = {**(params.pop("env_kwargs", None) or {}), **cli_env_kwargs}
    if args.n_envs is not None:
        params["n_envs"] = args.n_envs
    try:
        agents = probe_agents(factory, env_kwargs)
    except ValueError as exc:
        argument = "--env-kwargs" if cli_env_kwargs else "--env"
        raise CLIError(
            f"argument {argument}: {env_spec}(**{env_kwargs}) failed ({exc}); pass keywords that the env accepts"
        ) from exc
    graph = make_graph(args.graph, agents, args.graph_seed)
    try:
        ConsensusManager(graph, agents)
    except ValueError as exc:
        raise CLIError(f"argument --graph: {_one_line(exc)}") from exc
    run_dir = next_run_dir(args.log_folder, f"{args.algo}_{args.env if args.env in ENVS else env_short_name(env_spec)}")
    try:
        team = DecoTeam(
            algo_class,
            lambda: factory(**env_kwargs),
            graph,
            seed=args.seed,
            verbose=args.verbose,
            tensorboard_log=os.path.join(run_dir, "tb") if args.tensorboard else None,
            monitor_dir=run_dir,
            **params,
        )
    except (ValueError, TypeError, AssertionError) as exc:
        text = _one_line(exc)
        # The constructors name the parameter they refuse: point at the argument that set it.
        named = [key for key in params if re.search(rf"\b{re.escape(key)}\b", text)]
        where = f"argument {source(named[0])}: " if named else ""
        raise CLIError(f"{where}cannot build a {algo_class.__name__} team on {env_spec}: {text}") from exc
    os.makedirs(run_dir)
    config = {
        "algo": args.algo,
        "env": env_spec,
        "env_kwargs": env_kwargs,
        "graph": args.graph,
        "graph_edges": [
            [agents[u] if isinstance(u, int) else u, agents[v] if isinstance(v, int) else v] for u, v in graph.edges()
        ],
        "timesteps": args.timesteps,
        "seed": args.seed,
        "hyperparams": params,
        "sb3_deco_version": sb3_deco.__version__,
    }
    with open(os.path.join(run_dir, CONFIG_FILE), "w") as f:
        yaml.safe_dump(config, f, sort_keys=False)
    callbacks: list[Any] = [TeamCheckpointCallback(args.save_freq, os.path.join(run_dir, "checkpoints"))]
    if args.eval_freq:
        callbacks.append(
            TeamEvalCallback(
                args.eval_freq,
                n_eval_episodes=args.eval_episodes,
                eval_seed=args.eval_seed,
                best_model_save_path=os.path.join(run_dir, "best"),
                log_path=os.path.join(run_dir, "eval"),
                verbose=args.verbose,
            )
        )
    team.learn(args.timesteps, callback=callbacks, progress_bar=args.progress_bar)
    team.save(os.path.join(run_dir, "team"))
    print(f"trained {args.algo} on {env_spec} for {team.num_timesteps} joint steps; run folder {run_dir}")
    return run_dir


def cmd_evaluate(args: argparse.Namespace) -> dict[str, Any]:
    team, make_env, _ = load_run_team(args.path)
    stats = team.evaluate_episodes(args.episodes, deterministic=not args.stochastic, seed=args.seed)
    env = make_env()
    baseline = run_episodes(env, random_policy(env, seed=args.seed), args.episodes, args.seed, team_agents=team.agents)
    diff = np.asarray(stats.returns) - np.asarray(baseline.returns)
    result: dict[str, Any] = {
        "episodes": args.episodes,
        "seed": args.seed,
        "deterministic": not args.stochastic,
        "team_return": _mean_std(stats.returns),
        "random_return": _mean_std(baseline.returns),
        "paired_gain_vs_random": {"mean": float(diff.mean()), "se": float(diff.std(ddof=1) / np.sqrt(len(diff)))},
    }
    if any(stats.scores):
        result["score"] = _mean_std(stats.scores)
    for key, values in stats.info_final.items():
        result[f"{key} (last step)"] = _mean_std(values)
    for key, values in stats.info_sums.items():
        result[f"{key} (per episode)"] = _mean_std(values)
    print(f"{team.algo_class.__name__} team, {args.episodes} episodes from reset seed {args.seed}")
    for key, value in result.items():
        if isinstance(value, dict) and "std" in value:
            print(f"  {key:<32} {value['mean']:9.3f} ± {value['std']:.3f} (std)")
    gain = result["paired_gain_vs_random"]
    print(f"  {'gain vs uniform random (paired)':<32} {gain['mean']:+9.3f} ± {gain['se']:.3f} (SE)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


def _mean_std(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    return {"mean": float(arr.mean()), "std": float(arr.std())}


def cmd_render(args: argparse.Namespace) -> str:
    from PIL import Image

    check_animation_path(args.out)
    team, make_env, _ = load_run_team(args.path, render_mode="rgb_array")
    env = make_env()
    obs, _ = env.reset(seed=args.seed)
    frames = [env.render()]
    for _ in range(args.max_steps):
        actions, _ = team.predict(obs, deterministic=not args.stochastic)
        obs, _, terms, truncs, _ = env.step(actions)
        frames.append(env.render())
        if not env.agents or all(terms.get(a, False) or truncs.get(a, False) for a in actions):
            break
    env.close()
    if frames[0] is None or not isinstance(frames[0], np.ndarray):
        raise CLIError("the env returned no rgb_array frame: it needs render_mode='rgb_array' support")
    images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    images[0].save(args.out, save_all=True, append_images=images[1:], duration=int(1000 / args.fps), loop=0)
    print(f"wrote {args.out}: {len(images)} frames of {images[0].size[0]}x{images[0].size[1]}")
    return args.out


def read_monitor(path: str) -> np.ndarray:
    """:return: ``(episodes, 2)`` the cumulative joint steps at each episode's end and its team return"""
    with open(path) as f:
        rows = [row for row in csv.reader(line for line in f if not line.startswith("#"))]
    header, data = rows[0], rows[1:]
    r, length = header.index("r"), header.index("l")
    returns = np.array([float(row[r]) for row in data])
    lengths = np.array([float(row[length]) for row in data])
    # Episodes of all env copies interleave; their lengths add up to the joint steps taken.
    return np.stack([np.cumsum(lengths), returns], axis=1) if len(data) else np.zeros((0, 2))


def run_group(folder: str) -> tuple[str, str, str]:
    """
    :param folder: the folder of a run's monitor CSV
    :return: the run's group (its algorithm, env and env keywords, from the run's ``config.yml``), the group's label
        and its env keywords as text; a folder without a config is grouped by its name without the ``_<n>``
    """
    try:
        _, config = find_run(folder)
    except CLIError:
        name = re.sub(r"_\d+$", "", os.path.basename(folder))
        return f"folder {name}", name, ""
    algo, env, kwargs = config.get("algo"), str(config.get("env")), config.get("env_kwargs") or {}
    env_name = next((name for name, spec in ENVS.items() if spec == env), None) or env_short_name(env)
    detail = " ".join(f"{k}={v}" for k, v in sorted(kwargs.items()))
    return json.dumps([algo, env, kwargs], sort_keys=True, default=str), f"{algo} on {env_name}", detail


def cmd_plot(args: argparse.Namespace) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    check_figure_path(args.out)
    groups: dict[str, list[np.ndarray]] = {}
    labels: dict[str, tuple[str, str]] = {}
    for folder in args.logdirs:
        monitors = [os.path.join(d, MONITOR_FILE) for d, _, files in os.walk(folder) if MONITOR_FILE in files]
        if not monitors:
            raise CLIError(f"argument logdirs: no {MONITOR_FILE} under {folder!r}; pass run folders of sb3-deco train")
        for monitor in sorted(monitors):
            key, label, detail = run_group(os.path.dirname(os.path.abspath(monitor)))
            groups.setdefault(key, []).append(read_monitor(monitor))
            labels[key] = (label, detail)
    names = {}
    for key, (label, detail) in labels.items():
        # Groups that share a label (same algorithm and env, other env keywords) are told apart by their keywords.
        clash = sum(other == label for other, _ in labels.values()) > 1
        names[key] = f"{label} {detail}" if clash and detail else label
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, runs in sorted(groups.items(), key=lambda item: names[item[0]]):
        name = names[key]
        ends = [run[-1, 0] for run in runs if len(run)]
        if not ends:
            raise CLIError(f"argument logdirs: the runs of {name} have no finished episode yet")
        end = min(ends)
        grid = np.linspace(end / args.bins, end, args.bins)
        curves = []
        for run in runs:
            # Mean return of the episodes that ended in each bin.
            idx = np.minimum(np.searchsorted(grid, run[:, 0]), args.bins - 1)
            curves.append([run[idx == b, 1].mean() if (idx == b).any() else np.nan for b in range(args.bins)])
        arr = np.asarray(curves)
        mean = np.nanmean(arr, axis=0)
        ax.plot(grid, mean, label=f"{name} ({len(runs)} run{'s' if len(runs) > 1 else ''})")
        if len(runs) > 1:
            std = np.nanstd(arr, axis=0)
            ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("joint env steps")
    ax.set_ylabel("team return (training episodes)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}: {len(groups)} curve(s) from {sum(len(r) for r in groups.values())} run(s)")
    return args.out


# ------------------------------------------------------------------ entry point
class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors on one line (no usage block): ``sb3-deco train: error: argument ...``."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="sb3-deco", description="Train, evaluate, render and plot networked sb3_deco teams (RL-Zoo-like)."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a team and save it in a new run folder")
    train.add_argument("--algo", default="qdeco", help=f"one of {sorted(ALGOS)}")
    train.add_argument("--env", default="spread", help=f"{sorted(ENVS)} or module:factory")
    train.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="env keywords, e.g. N:3")
    train.add_argument("--graph", default="ring", help=f"{list(GRAPHS)} or an edge-list / GraphML file")
    train.add_argument("--graph-seed", type=int, default=0, help="seed of --graph random")
    train.add_argument("--timesteps", type=positive_int, default=500_000, help="joint env steps (>= 1)")
    train.add_argument("--hyperparams", help="a YAML file (algorithm -> keywords); the shipped one by default")
    train.add_argument("--hyperparams-override", "-params", nargs="*", metavar="KEY:VALUE", help="override keys")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--n-envs", type=positive_int)
    train.add_argument("-f", "--log-folder", default="logs")
    train.add_argument("--save-freq", type=positive_int, default=100_000, help="joint steps between team checkpoints")
    train.add_argument(
        "--eval-freq", type=non_negative_int, default=0, help="joint steps between evaluations (0: none)"
    )
    train.add_argument("--eval-episodes", type=positive_int, default=20)
    train.add_argument("--eval-seed", type=int, default=10_000)
    train.add_argument("--tensorboard", action="store_true", help="log to <run>/tb")
    train.add_argument("--progress-bar", action="store_true")
    train.add_argument("--verbose", type=int, default=1)
    train.set_defaults(func=cmd_train)

    evaluate = sub.add_parser("evaluate", help="team return (and Spread's score, landmarks, collisions) vs random")
    evaluate.add_argument("path", help="a run folder, or a team/checkpoint folder inside one")
    evaluate.add_argument("--episodes", type=positive_int, default=100)
    evaluate.add_argument("--seed", type=int, default=10_000, help="episode k is reset with seed + k")
    evaluate.add_argument("--stochastic", action="store_true", help="sample actions instead of the modes")
    evaluate.add_argument("--json", help="also write the numbers to this file")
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
    """:return: the exit status: 0, or 2 for a bad command line (one line on stderr says what to change)"""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse printed the error (2) or the help (0)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        args.func(args)
    except (CLIError, FileNotFoundError) as exc:
        print(f"sb3-deco {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
