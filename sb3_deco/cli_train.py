"""``sb3-deco train`` and ``sb3-deco resume``: a team trained into a run folder, and a run continued from it.

``train`` checks every argument, builds the env once and constructs the team before the run folder exists, so a
refused command leaves nothing behind. Both save checkpoints while training (and on Ctrl-C, after which they say
where and how to resume) and the final team at the end.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
import yaml

import sb3_deco
from sb3_deco.cli_checks import CLIError, check_hyperparams, env_short_name, next_run_dir, parse_kwargs
from sb3_deco.cli_setup import (
    ALGOS,
    CONFIG_FILE,
    ENVS,
    env_copies_kwargs,
    find_run,
    latest_team,
    load_hyperparams,
    make_graph,
    nest_hyperparams,
    one_line,
    resolve_env,
    run_env,
    saved_steps,
)
from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.consensus.manager import ConsensusManager
from sb3_deco.common.param_checks import check_learner_numbers
from sb3_deco.common.team.callbacks import BEST_FILE, TeamCheckpointCallback, TeamEvalCallback
from sb3_deco.common.team.config import HYPERPARAM_SECTIONS, team_keywords
from sb3_deco.common.team.persistence import team_folder
from sb3_deco.common.team.team import DecoTeam
from sb3_deco.common.vec_env.resolution import probe_agents

#: ``train``'s options that ``resume`` reuses, as ``config.yml`` records them (with ``train``'s defaults).
RUN_OPTIONS = {"save_freq": 100_000, "eval_freq": 0, "eval_episodes": 20, "eval_seed": 10_000, "tensorboard": False}
#: The sections of a hyperparameter file, merged key by key with ``-params``: the team's, and the algorithm's
#: ``estimator`` keyword (passed on as it is).
SECTIONS = (*HYPERPARAM_SECTIONS, "estimator")
#: The team's own keys of a run's hyperparameters that a load takes again (the others are saved with the team).
LOAD_KEYS = ("env_workers", "torch_threads", "memory_limit")


class TrainingInterrupted(Exception):
    """Ctrl-C during ``train`` or ``resume``: the message says where the checkpoint is and how to go on."""


@dataclass
class TeamSetup:
    """What ``train`` and ``tune`` check before they build a team: the learner, the env, the graph and the keywords."""

    algo_class: type[DecoOnPolicyAlgorithm]
    env_spec: str
    factory: Callable[..., Any]
    env_kwargs: dict[str, Any]
    params: dict[str, Any]
    agents: list[str]
    graph: nx.Graph
    #: which argument set a hyperparameter, for the messages
    source: Callable[[str], str]

    def env_fn(self) -> Callable[[], Any]:
        """:return: the zero-argument factory the team is given (a partial: it pickles for worker processes)"""
        return functools.partial(self.factory, **self.env_kwargs)


def prepare_team(args: argparse.Namespace) -> TeamSetup:
    """
    Check ``--algo``, ``--env``, ``--env-kwargs``, the hyperparameters and ``--graph``, building the env once.

    :raises CLIError: naming the argument to change
    """
    if args.algo not in ALGOS:
        raise CLIError(f"argument --algo: unknown algorithm {args.algo!r}: use one of {sorted(ALGOS)}")
    algo_class = ALGOS[args.algo]
    env_spec, factory = resolve_env(args.env)
    file = f"--hyperparams ({args.hyperparams})" if args.hyperparams else f"the shipped hyperparameters of {args.env}"
    params = nest_hyperparams(load_hyperparams(args.env, args.algo, args.hyperparams), file)
    overrides = nest_hyperparams(parse_kwargs(args.hyperparams_override, "-params/--hyperparams-override"), "-params")
    # An override of a section's key keeps the file's other keys of that section.
    sections = {
        key: {**(params.get(key) or {}), **overrides[key]}
        for key in SECTIONS
        if isinstance(params.get(key) or {}, dict) and isinstance(overrides.get(key), dict)
    }
    params.update({**overrides, **sections})
    overridden = {*overrides, *(k for key in SECTIONS for k in overrides.get(key) or {})}

    def source(key: str) -> str:
        if key == "n_envs" and args.n_envs is not None:
            return "--n-envs"
        return "-params" if key in overridden else file

    check_hyperparams(algo_class, DecoTeam, params, source)
    try:
        check_learner_numbers(params)
    except ValueError as exc:
        raise CLIError(f"argument {source(str(exc).split()[0])}: {one_line(exc)}") from exc  # it names the key
    cli_env_kwargs = parse_kwargs(args.env_kwargs, "--env-kwargs")
    env_kwargs = {**(params.pop("env_kwargs", None) or {}), **cli_env_kwargs}
    if args.n_envs is not None:
        params["n_envs"] = args.n_envs
    # An env that needs a process per copy (SUMO with libsumo) gets them, and fewer are refused.
    needed = env_copies_kwargs(factory, int(params.get("n_envs", 1)))
    team = params.get("team", {})
    if "env_workers" not in team:
        if needed:
            params["team"] = {**team, **needed}
    elif needed and isinstance(team["env_workers"], int) and team["env_workers"] < needed["env_workers"]:
        raise CLIError(
            f"argument {source('env_workers')}: env_workers={team['env_workers']} is too few for "
            f"{params.get('n_envs', 1)} copies of {env_spec}, which needs {needed['env_workers']} worker processes "
            f"(one per copy); leave env_workers out to get them"
        )
    try:
        agents = probe_agents(factory, env_kwargs)
    except ValueError as exc:
        argument = "--env-kwargs" if cli_env_kwargs else "--env"
        raise CLIError(
            f"argument {argument}: {env_spec}(**{env_kwargs}) failed ({exc}); pass keywords that the env accepts"
        ) from exc
    graph = make_graph(args.graph, agents, args.graph_seed, lambda: factory(**env_kwargs))
    try:
        ConsensusManager(graph, agents)
    except ValueError as exc:
        raise CLIError(f"argument --graph: {one_line(exc)}") from exc
    return TeamSetup(algo_class, env_spec, factory, env_kwargs, params, agents, graph, source)


def cmd_train(args: argparse.Namespace) -> str:
    # Everything is checked, the env built once and the team constructed before the run folder exists.
    setup = prepare_team(args)
    algo_class, params, agents = setup.algo_class, setup.params, setup.agents
    run_dir = next_run_dir(
        args.log_folder, f"{args.algo}_{args.env if args.env in ENVS else env_short_name(setup.env_spec)}"
    )
    keywords = team_keywords(params)
    keywords["config"] = {**keywords.get("config", {}), "monitor_dir": run_dir}
    try:
        team = DecoTeam(
            algo_class,
            setup.env_fn(),
            setup.graph,
            seed=args.seed,
            verbose=args.verbose,
            tensorboard_log=os.path.join(run_dir, "tb") if args.tensorboard else None,
            **keywords,
        )
    except (ValueError, TypeError, AssertionError) as exc:
        text = one_line(exc)
        # The constructors name the parameter they refuse: point at the argument that set it.
        keys = [*params, *(k for key in HYPERPARAM_SECTIONS for k in params.get(key, {}))]
        named = [key for key in keys if re.search(rf"\b{re.escape(key)}\b", text)]
        where = f"argument {setup.source(named[0])}: " if named else ""
        raise CLIError(f"{where}cannot build a {algo_class.__name__} team on {setup.env_spec}: {text}") from exc
    os.makedirs(run_dir)
    config = {
        "algo": args.algo,
        "env": setup.env_spec,
        "env_kwargs": setup.env_kwargs,
        "graph": args.graph,
        "graph_edges": [
            [agents[u] if isinstance(u, int) else u, agents[v] if isinstance(v, int) else v]
            for u, v in setup.graph.edges()
        ],
        "timesteps": args.timesteps,
        "seed": args.seed,
        "hyperparams": params,
        "options": {key: getattr(args, key) for key in RUN_OPTIONS},
        "sb3_deco_version": sb3_deco.__version__,
    }
    write_config(run_dir, config)
    train_run(team, run_dir, config, args.timesteps, args, resuming=False)
    print(f"trained {args.algo} on {setup.env_spec} for {team.num_timesteps} joint steps; run folder {run_dir}")
    return run_dir


def cmd_resume(args: argparse.Namespace) -> str:
    run_dir, config = find_run(args.path)
    if os.path.abspath(args.path) != run_dir:
        raise CLIError(f"argument path: {args.path!r} is inside the run folder {run_dir!r}; pass the run folder")
    folder = latest_team(run_dir)
    done, total = saved_steps(folder), args.timesteps or int(config["timesteps"])
    if done >= total:
        raise CLIError(
            f"argument --timesteps: {run_dir} has trained {done} of its {total} joint steps; pass a larger total "
            "--timesteps to train on"
        )
    options = {**RUN_OPTIONS, **(config.get("options") or {})}
    hyper = config.get("hyperparams") or {}
    # config.yml holds the team's keys under team: (flat in the runs of older versions).
    recorded = {**hyper, **(hyper.get("team") or {})}
    team = DecoTeam.load(
        team_folder(folder),
        env=run_env(config),
        verbose=args.verbose,
        tensorboard_log=os.path.join(run_dir, "tb") if options["tensorboard"] else None,
        config={"monitor_dir": run_dir, **{key: recorded[key] for key in LOAD_KEYS if key in recorded}},
    )
    if total != config["timesteps"]:
        write_config(run_dir, {**config, "timesteps": total})
    train_run(team, run_dir, config, total - done, argparse.Namespace(**options, **vars(args)), resuming=True)
    print(f"resumed {run_dir} from {done} to {team.num_timesteps} joint steps")
    return run_dir


def write_config(run_dir: str, config: dict[str, Any]) -> None:
    with open(os.path.join(run_dir, CONFIG_FILE), "w") as f:
        yaml.safe_dump(config, f, sort_keys=False)


def train_run(
    team: DecoTeam, run_dir: str, config: dict[str, Any], steps: int, args: argparse.Namespace, resuming: bool
) -> None:
    """
    Train ``team`` for ``steps`` more joint steps with the run's checkpoints and evaluations, then save it.

    :raises TrainingInterrupted: on Ctrl-C, once the checkpoint callback has saved the team
    """
    checkpoints = TeamCheckpointCallback(args.save_freq, os.path.join(run_dir, "checkpoints"))
    callbacks: list[Any] = [checkpoints]
    if args.eval_freq:
        evaluation = TeamEvalCallback(
            args.eval_freq,
            n_eval_episodes=args.eval_episodes,
            eval_seed=args.eval_seed,
            best_model_save_path=os.path.join(run_dir, "best"),
            log_path=os.path.join(run_dir, "eval"),
            verbose=args.verbose,
        )
        if resuming:
            restore_evaluations(evaluation, run_dir)
        callbacks.append(evaluation)
    try:
        team.learn(steps, callback=callbacks, progress_bar=args.progress_bar, reset_num_timesteps=not resuming)
        team.save(os.path.join(run_dir, "team"))
    except KeyboardInterrupt:
        team.close()
        where = checkpoints.last_saved or "no checkpoint (interrupted before training started)"
        raise TrainingInterrupted(
            f"interrupted at {team.num_timesteps} joint steps; saved {where}; resume with: sb3-deco resume {run_dir}"
        ) from None
    team.close()


def restore_evaluations(evaluation: TeamEvalCallback, run_dir: str) -> None:
    """Give a resumed run's evaluation callback the earlier rows of ``evaluations.npz`` and the best return."""
    path = os.path.join(run_dir, "eval", "evaluations.npz")
    if os.path.exists(path):
        with np.load(path) as data:
            evaluation.timesteps = [int(t) for t in data["timesteps"]]
            evaluation.results = data["results"].tolist()
            evaluation.scores = data["scores"].tolist()
            evaluation.ep_lengths = data["ep_lengths"].tolist()
    try:
        with open(os.path.join(team_folder(os.path.join(run_dir, "best")), BEST_FILE)) as f:
            evaluation.best_mean_return = float(yaml.safe_load(f)["mean_return"])
    except FileNotFoundError:
        pass  # no best team yet: the first evaluation sets it
