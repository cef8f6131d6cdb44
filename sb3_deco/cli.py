"""``sb3-deco``: train, evaluate, render and plot networked teams from the command line (issue 11), RL-Zoo-like.

::

    sb3-deco train --algo qdeco --env spread --graph ring --timesteps 500000 [--hyperparams file.yaml] \\
        [--seed 0] [--n-envs 8] [-f logs/] [--env-kwargs continuous_actions:True reward_mode:nearest]
    sb3-deco evaluate logs/qdeco_spread_1 --episodes 100 [--seed 0]
    sb3-deco render logs/qdeco_spread_1 --out episode.gif
    sb3-deco plot logs/qdeco_spread_1 logs/qdeco_spread_2 --out curves.png

``train`` writes a run folder ``<log folder>/<algo>_<env>_<n>/``: ``config.yml`` (what was run), ``team/`` (the
final team), ``checkpoints/`` (crash-safe, every ``--save-freq`` steps), ``best/`` and ``eval/`` (with
``--eval-freq``), and ``team.monitor.csv``. The other commands take a run folder, or any team folder inside one.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import inspect
import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from importlib import resources
from typing import Any

import networkx as nx
import numpy as np
import yaml
from pettingzoo import ParallelEnv

import sb3_deco
from sb3_deco.common.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.callbacks import TeamCheckpointCallback, TeamEvalCallback
from sb3_deco.common.evaluation import random_policy, run_episodes
from sb3_deco.common.persistence import TEAM_FILE, team_folder
from sb3_deco.common.team import DecoTeam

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
#: Built-in envs: name -> ``module:factory``.
ENVS = {"spread": "envs.spread:parallel_env", "random_mdp": "envs.random_mdp:parallel_env"}
GRAPHS = ("ring", "star", "complete", "path", "random")
#: DecoTeam's own keywords that a hyperparameter file may set (the rest go to the algorithm).
TEAM_KEYS = {
    "n_envs",
    "consensus_kwargs",
    "torch_threads",
    "fixed_policies",
    "env_workers",
    "rng_streams",
    "estimator_kappa",
    "stack_agents",
}
CONFIG_FILE = "config.yml"
MONITOR_FILE = "team.monitor.csv"


class CLIError(ValueError):
    """A bad command line; the message says what is valid."""


# ------------------------------------------------------------------ parsing helpers
def parse_value(text: str) -> Any:
    """``True``/``False``/``None``, numbers and YAML lists as such; anything else stays a string."""
    value = yaml.safe_load(text)
    return text if isinstance(value, dict) else value


def parse_kwargs(items: Sequence[str] | None) -> dict[str, Any]:
    """:param items: ``key:value`` strings (RL Zoo's ``--env-kwargs`` syntax)"""
    out = {}
    for item in items or []:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise CLIError(f"expected key:value, got {item!r}")
        out[key] = parse_value(value)
    return out


def resolve_env(name: str) -> tuple[str, Callable[..., ParallelEnv]]:
    """:return: the ``module:factory`` spec and the factory, for a built-in name or a ``module:factory``"""
    spec = ENVS.get(name, name)
    if ":" not in spec:
        raise CLIError(f"unknown env {name!r}: use one of {sorted(ENVS)} or module:factory (a ParallelEnv factory)")
    module, _, attr = spec.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise CLIError(f"cannot load env factory {spec!r}: {exc}") from exc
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
        graph = nx.read_graphml(kind) if kind.endswith(".graphml") else nx.read_edgelist(kind)
        # Nodes read from files are strings: indices become ints, names stay names.
        if all(str(node).isdigit() for node in graph.nodes):
            graph = nx.relabel_nodes(graph, {node: int(node) for node in graph.nodes})
    else:
        raise CLIError(f"unknown graph {kind!r}: use one of {list(GRAPHS)} or the path of an edge list or GraphML file")
    return graph


def load_hyperparams(env_name: str, algo: str, path: str | None) -> dict[str, Any]:
    """
    :return: the algorithm's entry of ``path`` (or of the shipped file for a built-in env; ``default`` when the
        algorithm has none), empty for an env without a file
    """
    if path is not None:
        with open(path) as f:
            table = yaml.safe_load(f) or {}
    elif env_name in ENVS:
        text = resources.files("sb3_deco.hyperparams").joinpath(f"{env_name}.yml").read_text()
        table = yaml.safe_load(text)
    else:
        return {}
    if not isinstance(table, dict):
        raise CLIError(f"{path}: a hyperparameter file maps algorithm names to keyword dicts")
    entry = table.get(algo, table.get("default", {}))
    return dict(entry or {})


def check_hyperparams(algo_class: type[DecoOnPolicyAlgorithm], params: dict[str, Any]) -> None:
    """:raises CLIError: naming every key that neither the algorithm nor DecoTeam accepts"""
    accepted = set()
    for cls in algo_class.__mro__:
        if "__init__" in vars(cls):
            accepted |= set(inspect.signature(cls.__init__).parameters)  # type: ignore[misc]
    accepted -= {"self", "policy", "env", "args", "kwargs", "_init_setup_model"}
    unknown = sorted(set(params) - accepted - TEAM_KEYS - {"env_kwargs", "policy"})
    if unknown:
        raise CLIError(
            f"{algo_class.__name__} does not accept the hyperparameter(s) {unknown}; valid keys: "
            f"{sorted(accepted | TEAM_KEYS | {'env_kwargs', 'policy'})}"
        )


def _next_run_dir(folder: str, name: str) -> str:
    os.makedirs(folder, exist_ok=True)
    taken = [int(m.group(1)) for d in os.listdir(folder) if (m := re.fullmatch(re.escape(name) + r"_(\d+)", d))]
    return os.path.join(folder, f"{name}_{max(taken, default=0) + 1}")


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


# ------------------------------------------------------------------ commands
def cmd_train(args: argparse.Namespace) -> str:
    if args.algo not in ALGOS:
        raise CLIError(f"unknown algorithm {args.algo!r}: use one of {sorted(ALGOS)}")
    algo_class = ALGOS[args.algo]
    env_spec, factory = resolve_env(args.env)
    params = load_hyperparams(args.env, args.algo, args.hyperparams)
    params.update(parse_kwargs(args.hyperparams_override))
    check_hyperparams(algo_class, params)
    env_kwargs = {**(params.pop("env_kwargs", None) or {}), **parse_kwargs(args.env_kwargs)}
    if args.n_envs is not None:
        params["n_envs"] = args.n_envs
    probe = factory(**env_kwargs)
    agents = list(probe.possible_agents)
    probe.close()
    graph = make_graph(args.graph, agents, args.graph_seed)
    env_name = args.env if args.env in ENVS else args.env.rsplit(":", 1)[-1]
    run_dir = _next_run_dir(args.log_folder, f"{args.algo}_{env_name}")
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


def cmd_plot(args: argparse.Namespace) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[np.ndarray]] = {}
    for folder in args.logdirs:
        monitors = [os.path.join(d, MONITOR_FILE) for d, _, files in os.walk(folder) if MONITOR_FILE in files]
        if not monitors:
            raise CLIError(f"no {MONITOR_FILE} under {folder!r}")
        for monitor in monitors:
            name = re.sub(r"_\d+$", "", os.path.basename(os.path.dirname(os.path.abspath(monitor))))
            groups.setdefault(name, []).append(read_monitor(monitor))
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, runs in sorted(groups.items()):
        end = min(run[-1, 0] for run in runs if len(run))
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
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sb3-deco", description="Train, evaluate, render and plot networked sb3_deco teams (RL-Zoo-like)."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a team and save it in a new run folder")
    train.add_argument("--algo", default="qdeco", help=f"one of {sorted(ALGOS)}")
    train.add_argument("--env", default="spread", help=f"{sorted(ENVS)} or module:factory")
    train.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="env keywords, e.g. N:3")
    train.add_argument("--graph", default="ring", help=f"{list(GRAPHS)} or an edge-list / GraphML file")
    train.add_argument("--graph-seed", type=int, default=0, help="seed of --graph random")
    train.add_argument("--timesteps", type=int, default=500_000, help="joint env steps")
    train.add_argument("--hyperparams", help="a YAML file (algorithm -> keywords); the shipped one by default")
    train.add_argument("--hyperparams-override", "-params", nargs="*", metavar="KEY:VALUE", help="override keys")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--n-envs", type=int)
    train.add_argument("-f", "--log-folder", default="logs")
    train.add_argument("--save-freq", type=int, default=100_000, help="joint steps between team checkpoints")
    train.add_argument("--eval-freq", type=int, default=0, help="joint steps between evaluations (0: none)")
    train.add_argument("--eval-episodes", type=int, default=20)
    train.add_argument("--eval-seed", type=int, default=10_000)
    train.add_argument("--tensorboard", action="store_true", help="log to <run>/tb")
    train.add_argument("--progress-bar", action="store_true")
    train.add_argument("--verbose", type=int, default=1)
    train.set_defaults(func=cmd_train)

    evaluate = sub.add_parser("evaluate", help="team return (and Spread's score, landmarks, collisions) vs random")
    evaluate.add_argument("path", help="a run folder, or a team/checkpoint folder inside one")
    evaluate.add_argument("--episodes", type=int, default=100)
    evaluate.add_argument("--seed", type=int, default=10_000, help="episode k is reset with seed + k")
    evaluate.add_argument("--stochastic", action="store_true", help="sample actions instead of the modes")
    evaluate.add_argument("--json", help="also write the numbers to this file")
    evaluate.set_defaults(func=cmd_evaluate)

    render = sub.add_parser("render", help="an episode rendered into a GIF")
    render.add_argument("path")
    render.add_argument("--out", default="episode.gif")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--max-steps", type=int, default=200)
    render.add_argument("--fps", type=float, default=10.0)
    render.add_argument("--stochastic", action="store_true")
    render.set_defaults(func=cmd_render)

    plot = sub.add_parser("plot", help="learning curves from team monitor CSVs, mean ± std over runs of one name")
    plot.add_argument("logdirs", nargs="+")
    plot.add_argument("--out", default="curves.png")
    plot.add_argument("--bins", type=int, default=20)
    plot.set_defaults(func=cmd_plot)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (CLIError, FileNotFoundError) as exc:
        print(f"sb3-deco {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
