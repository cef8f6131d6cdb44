"""What ``sb3-deco`` resolves before a run: the algorithm, the env factory, the graph, the hyperparameters, the run.

Everything here raises :class:`~sb3_deco.cli_checks.CLIError` with one line naming the argument, so that a bad
command line fails before a run folder is created.
"""

from __future__ import annotations

import importlib
import inspect
import json
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from importlib import resources
from typing import Any

import networkx as nx
import numpy as np
import yaml
from pettingzoo import ParallelEnv

import sb3_deco
from sb3_deco.cli_checks import CLIError
from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.team.config import DEPRECATED_KEYWORDS, HYPERPARAM_SECTIONS, OLD_CONSENSUS_KEYWORD
from sb3_deco.common.team.persistence import TEAM_FILE, team_folder
from sb3_deco.common.team.team import DecoTeam
from sb3_deco.common.vec_env.resolution import check_graph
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
#: Graphs built on the agents by name; ``env`` is the env's own ``graph`` attribute.
GRAPHS = ("ring", "star", "complete", "path", "random", "env")
CONFIG_FILE = "config.yml"
MONITOR_FILE = "team.monitor.csv"


def one_line(exc: BaseException) -> str:
    """:return: an exception's message on one line (its type where it has none)"""
    return " ".join(str(exc).split()) or type(exc).__name__


def _import(spec: str, argument: str, what: str) -> Any:
    """:return: the object ``module:name`` names, the working folder on the path as ``python -m`` puts it"""
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())  # a module file beside the user, as `python -m` and scripts find it
    module, _, attr = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise CLIError(f"argument {argument}: cannot load {what} {spec!r}: {exc}; check the module and name") from exc


def resolve_env(name: str) -> tuple[str, Callable[..., ParallelEnv]]:
    """:return: the ``module:factory`` spec and the factory, for a registered name or a ``module:factory``"""
    spec = ENVS.get(name, name)
    if ":" not in spec:
        raise CLIError(
            f"argument --env: unknown env {name!r}: use one of {sorted(ENVS)} or module:factory (a ParallelEnv factory)"
        )
    module, _, attr = spec.partition(":")
    spec = f"{current_module(module)}:{attr}"  # a run configured before a rename names the old module
    return spec, _import(spec, "--env", "env factory")


def env_copies_kwargs(factory: Callable[..., Any], n_envs: int) -> dict[str, Any]:
    """
    :return: the ``env_workers`` an env needs for ``n_envs`` copies, from its module's ``copies_kwargs(n_envs)``
        where it defines one (SUMO with libsumo: one worker process per copy), else nothing
    """
    hook = getattr(sys.modules.get(getattr(factory, "__module__", "") or ""), "copies_kwargs", None)
    if not callable(hook):
        return {}
    return {"env_workers": int(hook(n_envs).get("env_workers", 0))}


def _env_graph(kind: str, make_env: Callable[[], ParallelEnv]) -> Any:
    """:return: the env's own ``graph`` (``kind == "env"``) or ``function(env)`` for ``kind = "module:function"``"""
    env = make_env()
    try:
        if kind == "env":
            graph = getattr(getattr(env, "unwrapped", env), "graph", None)
            if graph is None:
                raise CLIError(
                    f"argument --graph: env has no graph of its own ({type(env).__name__} has no graph attribute); "
                    f"use one of {list(GRAPHS[:-1])}, a file, or module:function (a function of the env)"
                )
            return graph() if callable(graph) else graph
        function = _import(kind, "--graph", "graph function")
        try:
            return function(env)
        except Exception as exc:  # a user's function may raise anything: say which and why, on one line
            raise CLIError(f"argument --graph: {kind}(env) failed ({type(exc).__name__}: {one_line(exc)})") from exc
    finally:
        env.close()


def make_graph(
    kind: str, agents: Sequence[str], seed: int | None = None, make_env: Callable[[], ParallelEnv] | None = None
) -> nx.Graph:
    """
    :param kind: ``ring``, ``star``, ``complete``, ``path``, ``random`` (connected, seeded), ``env`` (the env's own
        ``graph``, e.g. SUMO's road network or CACC's platoon), ``module:function`` (a function of the env that
        returns a graph), or a file: an edge list (one ``u v`` pair per line, agent names or indices) or GraphML
    :param agents: the env's agents, in order
    :param seed: seed of ``random``
    :param make_env: builds the env (for ``env`` and ``module:function``)
    :raises CLIError: for an unknown kind, an unreadable file, or a graph that is not undirected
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
    elif (kind == "env" or ":" in kind) and make_env is not None:
        graph = _env_graph(kind, make_env)
    else:
        raise CLIError(
            f"argument --graph: unknown graph {kind!r}: use one of {list(GRAPHS)}, module:function or the path of "
            "an edge list or GraphML file"
        )
    try:
        check_graph(graph, n)
    except ValueError as exc:
        raise CLIError(f"argument --graph: {kind!r} gives no usable graph: {one_line(exc)}") from exc
    return graph


def load_hyperparams(env_name: str, algo: str, path: str | None) -> dict[str, Any]:
    """
    :return: the algorithm's entry of ``path`` (or of the shipped file for a registered env; ``default`` when the
        algorithm has none), empty for an env without a file
    :raises CLIError: for a file ``path`` that cannot be read, is not a mapping of algorithms, or has neither the
        algorithm's entry nor ``default`` (a misspelt key would otherwise train silently at the library's defaults)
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
    if not isinstance(table, dict) or not isinstance(entry, (dict, type(None))):
        raise CLIError(f"argument --hyperparams: {path} must map algorithm names (or default) to dicts of keywords")
    if path is not None and algo not in table and "default" not in table:
        raise CLIError(
            f"argument --hyperparams: {path} has no {algo} entry nor a default one; its entries: {sorted(table)}"
        )
    return dict(entry or {})


def nest_hyperparams(params: dict[str, Any], where: str) -> dict[str, Any]:
    """
    Hyperparameters with the team's options in their sections: an old file's flat team keys move into ``team:``
    and its ``consensus_kwargs`` becomes ``consensus:``, with one ``DeprecationWarning`` that says so; ``n_envs``
    given in ``team:`` moves to the top (where ``--n-envs`` sets it).

    :param params: one algorithm's entry of a hyperparameter file, or the ``-params`` overrides
    :param where: the argument ``params`` came from (for the messages)
    :return: the hyperparameters, nested
    :raises CLIError: for a section that is not a mapping, or a key set both flat and in its section
    """
    out = dict(params)
    for section in HYPERPARAM_SECTIONS:
        if not isinstance(out.get(section) or {}, dict):
            raise CLIError(f"argument {where}: {section} must map option names to values, got {out[section]!r}")
        out[section] = dict(out.get(section) or {})
    old = [key for key in out if key in DEPRECATED_KEYWORDS]
    for key in old:
        if key in out["team"]:
            raise CLIError(f"argument {where}: {key} is set both flat and under team:; keep the one under team:")
        out["team"][key] = out.pop(key)
    if OLD_CONSENSUS_KEYWORD in out:
        if out["consensus"]:
            raise CLIError(f"argument {where}: consensus_kwargs and consensus: both set the consensus; keep consensus:")
        out["consensus"] = dict(out.pop(OLD_CONSENSUS_KEYWORD) or {})
        old.append(OLD_CONSENSUS_KEYWORD)
    if old:
        moves = [f"{key} under team:" for key in old if key != OLD_CONSENSUS_KEYWORD]
        moves += ["consensus_kwargs' keys under consensus:"] * (OLD_CONSENSUS_KEYWORD in old)
        warnings.warn(
            f"{where}: the flat keys {old} are deprecated: put {' and '.join(moves)}", DeprecationWarning, stacklevel=2
        )
    if "n_envs" in out["team"]:
        if "n_envs" in out:
            raise CLIError(f"argument {where}: n_envs is set both at the top and under team:; keep one")
        out["n_envs"] = out["team"].pop("n_envs")
    return {key: value for key, value in out.items() if value != {} or key not in HYPERPARAM_SECTIONS}


def find_run(path: str) -> tuple[str, dict[str, Any]]:
    """:return: the run folder holding ``config.yml`` (``path`` or a parent of it) and the config"""
    here = os.path.abspath(path)
    for _ in range(4):
        if os.path.exists(os.path.join(here, CONFIG_FILE)):
            with open(os.path.join(here, CONFIG_FILE)) as f:
                return here, yaml.safe_load(f)
        here = os.path.dirname(here)
    raise CLIError(f"no {CONFIG_FILE} in {path!r} or its parents: not a run folder written by `sb3-deco train`")


def saved_steps(folder: str) -> int:
    """:return: the joint steps of the team saved in ``folder`` (a team or checkpoint folder; -1 if none)"""
    try:
        with open(os.path.join(team_folder(folder), TEAM_FILE)) as f:
            return int(json.load(f).get("num_timesteps", 0))
    except (FileNotFoundError, ValueError):
        return -1


def latest_team(run_dir: str) -> str:
    """:return: the folder of the run's most trained team: its final ``team/`` or its latest checkpoint"""
    candidates = [os.path.join(run_dir, "team"), os.path.join(run_dir, "checkpoints")]
    best = max(candidates, key=saved_steps)
    if saved_steps(best) < 0:
        raise CLIError(f"no saved team in {run_dir!r} (neither team/ nor checkpoints/): training never got going")
    return best


def _accepts(function: Callable[..., Any], name: str) -> bool:
    """:return: whether ``function`` takes a keyword ``name`` (True where its signature cannot be read)"""
    try:
        parameters = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):  # a builtin or C callable: let the call tell
        return True
    return any(p.name == name or p.kind == inspect.Parameter.VAR_KEYWORD for p in parameters)


def run_env(config: dict[str, Any], render_mode: str | None = None) -> Callable[[], ParallelEnv]:
    """
    :return: a factory of the run's env (with ``render_mode`` where given)
    :raises CLIError: if the factory does not accept ``render_mode``
    """
    spec, factory = resolve_env(config["env"])
    env_kwargs = dict(config.get("env_kwargs") or {})
    if render_mode is not None:
        if not _accepts(factory, "render_mode"):
            raise CLIError(
                f"the env factory {spec} has no render_mode parameter: render needs it to accept "
                "render_mode='rgb_array' (and return rgb_array frames from render())"
            )
        env_kwargs["render_mode"] = render_mode

    def make_env() -> ParallelEnv:
        try:
            return factory(**env_kwargs)
        except TypeError as exc:  # a factory taking **kwargs whose env refuses render_mode
            if render_mode is None or "render_mode" not in str(exc):
                raise
            raise CLIError(
                f"the env factory {spec} does not accept render_mode ({one_line(exc)}): render needs it to accept "
                "render_mode='rgb_array'"
            ) from exc

    return make_env


def load_run_team(
    path: str, render_mode: str | None = None, env_kwargs: dict[str, Any] | None = None
) -> tuple[DecoTeam, Callable[[], ParallelEnv], dict]:
    """:return: the team in ``path`` (a run folder: its final team; or a team/checkpoint folder), its env factory
    (with ``env_kwargs`` over the run's own env keywords) and the run's config"""
    run_dir, config = find_run(path)
    if env_kwargs:
        config = {**config, "env_kwargs": {**(config.get("env_kwargs") or {}), **env_kwargs}}
    make_env = run_env(config, render_mode)
    folder = latest_team(run_dir) if os.path.abspath(path) == run_dir else path
    team = DecoTeam.load(team_folder(folder), env=make_env, n_envs=1)
    return team, make_env, config
