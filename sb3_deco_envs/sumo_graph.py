"""The communication graph of a SUMO network's traffic lights: signals linked by a road are neighbours.

Two traffic lights are joined when a road leads from a junction one of them controls to a junction the other
controls, directly or through junctions that no agent controls (priority junctions, dead ends); the search does not
pass through a third signal. Roads count in either direction (a one-way street still links its two ends), so the
graph is undirected, as consensus needs. Only ``sumolib`` is used (no simulation runs)::

    graph = signal_graph(net_file, agents=env.possible_agents)   # or env_graph(env)
    team = DecoTeam(QDeco, make_env, graph)
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from typing import Any

import networkx as nx


def _controlled_junctions(net: Any, agents: set[str] | None) -> dict[str, str]:
    """:return: junction id -> id of the traffic light that controls it (the junctions its links enter)"""
    owner: dict[str, str] = {}
    for tls in net.getTrafficLights():
        if agents is not None and tls.getID() not in agents:
            continue
        for in_lane, _out_lane, _index in tls.getConnections():
            owner[in_lane.getEdge().getToNode().getID()] = tls.getID()
    return owner


def signal_graph(
    net_file: str,
    agents: Sequence[str] | None = None,
    max_length: float | None = None,
) -> nx.Graph:
    """
    :param net_file: a SUMO network (``.net.xml``)
    :param agents: the traffic lights that are agents, in order (e.g. ``env.possible_agents``); all of the
        network's traffic lights by default. Signals not listed are treated as unsignalised junctions
    :param max_length: join two signals only when the shortest such road path is at most this many metres
        (``None``: any length)
    :return: an undirected graph whose nodes are the agents' names (in ``agents`` order); an edge's ``length``
        is the shortest linking road path in metres
    :raises ValueError: for agents that are not traffic lights of the network
    """
    import sumolib

    net = sumolib.net.readNet(net_file)
    names = [tls.getID() for tls in net.getTrafficLights()] if agents is None else list(agents)
    owner = _controlled_junctions(net, set(names))
    unknown = sorted(set(names) - set(owner.values()))
    if unknown:
        raise ValueError(f"agents {unknown} control no junction of {net_file}: pass the network's traffic light ids")
    roads: dict[str, dict[str, float]] = {}
    for edge in net.getEdges():
        u, v, length = edge.getFromNode().getID(), edge.getToNode().getID(), float(edge.getLength())
        if u == v:
            continue
        for a, b in ((u, v), (v, u)):
            roads.setdefault(a, {})
            roads[a][b] = min(length, roads[a].get(b, float("inf")))
    graph = nx.Graph()
    graph.add_nodes_from(names)
    for signal in names:
        # Dijkstra from the signal's own junctions, expanding only through junctions no other agent controls.
        dist = {j: 0.0 for j, o in owner.items() if o == signal}
        heap = [(0.0, j) for j in dist]
        heapq.heapify(heap)
        while heap:
            d, junction = heapq.heappop(heap)
            if d > dist.get(junction, float("inf")):
                continue
            other = owner.get(junction)
            if other is not None and other != signal:
                if not graph.has_edge(signal, other) or graph[signal][other]["length"] > d:
                    graph.add_edge(signal, other, length=d)
                continue
            for nxt, length in roads.get(junction, {}).items():
                nd = d + length
                if (max_length is None or nd <= max_length) and nd < dist.get(nxt, float("inf")):
                    dist[nxt] = nd
                    heapq.heappush(heap, (nd, nxt))
    return graph


def env_graph(env: Any, max_length: float | None = None) -> nx.Graph:
    """
    :param env: an :class:`sb3_deco_envs.sumo.SumoParallelEnv` (anything with ``net_file`` and ``possible_agents``)
    :param max_length: as for :func:`signal_graph`
    :return: :func:`signal_graph` of its network, with its agents as nodes
    """
    return signal_graph(env.net_file, list(env.possible_agents), max_length)
