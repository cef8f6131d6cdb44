"""What the user passed as ``env``, ``graph`` and ``n_envs``: checked and resolved before any network is built."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeAlias

import networkx as nx
import numpy as np
from pettingzoo import ParallelEnv

EnvSpec: TypeAlias = Callable[[], ParallelEnv] | ParallelEnv


def is_parallel_env(env: Any) -> bool:
    return hasattr(env, "possible_agents") and callable(getattr(env, "step", None))


def check_n_envs(n_envs: Any) -> int:
    """
    :param n_envs: the number of env copies the user asked for
    :return: it as an int
    :raises ValueError: unless it is an integer >= 1 (``1.5``, ``"2"`` or ``True`` are refused, not rounded)
    """
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or int(n_envs) < 1:
        raise ValueError(f"n_envs must be an integer >= 1 (the number of env copies), got {n_envs!r}")
    return int(n_envs)


def check_graph(graph: Any, n_agents: int) -> None:
    """
    :raises ValueError: if ``graph`` is not a plain undirected networkx graph (the consensus manager checks its
        nodes and edges); a directed or multi-graph is refused rather than silently made undirected
    """
    if not isinstance(graph, nx.Graph):
        raise ValueError(
            f"graph must be a networkx.Graph whose nodes are the agents (names, or 0..{n_agents - 1}), e.g. "
            f"networkx.cycle_graph({n_agents}); got {type(graph).__name__}"
        )
    if graph.is_directed() or graph.is_multigraph():
        # Consensus exchanges both ways over every edge: a one-way link cannot be honoured.
        fix = "G.to_undirected()" if not graph.is_multigraph() else "networkx.Graph(G)"
        raise ValueError(
            f"graph must be an undirected networkx.Graph, got a {type(graph).__name__}: consensus exchanges over "
            f"each edge both ways; pass {fix} if that is what you mean"
        )


def env_factory(env: EnvSpec, n_envs: int) -> tuple[Callable[[], ParallelEnv] | None, ParallelEnv | None]:
    """
    Resolve what the user passed as ``env``.

    :param env: a zero-argument factory, or a ParallelEnv instance
    :param n_envs: number of copies that will be needed
    :return: a factory (None when only the instance can be used) and the instance (None for a factory)
    :raises ValueError: if copies are needed but cannot be made
    """
    if is_parallel_env(env):
        kwargs = getattr(env, "_ezpickle_kwargs", None)
        args = getattr(env, "_ezpickle_args", None)
        if kwargs is not None or args is not None:
            cls = type(env)
            return (lambda: cls(*(args or ()), **(kwargs or {}))), env  # type: ignore[return-value, misc]
        if n_envs > 1:
            raise ValueError(
                f"n_envs={n_envs} needs copies of the env, but this {type(env).__name__} instance has no EzPickle "
                "arguments to rebuild it from; pass a zero-argument factory (e.g. lambda: make_env()) instead"
            )
        return None, env
    if callable(env):
        return env, None
    raise ValueError(f"env must be a PettingZoo ParallelEnv or a zero-argument factory, got {type(env).__name__}")


def probe_agents(factory: Callable[..., Any], kwargs: dict[str, Any]) -> list[str]:
    """
    Build the env once from ``factory(**kwargs)``, so that bad keywords fail before anything else is made.

    :return: its ``possible_agents``
    :raises ValueError: with the env's own complaint on one line, if it cannot be built or is not a ParallelEnv
    """
    try:
        env = factory(**kwargs)
    except Exception as exc:  # an env may raise anything for bad keywords: report it, with its type
        text = " ".join(str(exc).split()) or "no message"
        raise ValueError(f"{type(exc).__name__}: {text}") from exc
    if not is_parallel_env(env):
        raise ValueError(
            f"it made a {type(env).__name__}, not a PettingZoo ParallelEnv (an AEC env converts with "
            "pettingzoo.utils.conversions.aec_to_parallel)"
        )
    try:
        return list(env.possible_agents)
    finally:
        env.close()
