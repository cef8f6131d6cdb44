"""Consensus over a communication graph: the mixing step ``λ^i ← Σ_j c_t(i, j) λ̃^j``.

Line 14 of Alg. 1 and 2 of the paper. The rule itself lives here once, for every caller: :func:`aggregate` is one
agent's step of a round (the weighted mean, or :func:`wmsr_aggregate`), :func:`mix_stacked` one round of agents
whose vectors are rows of one tensor, and :class:`RoundSchedule` the order of a rollout's local fits and rounds.
:class:`ConsensusManager` (one process), :class:`~sb3_deco.common.consensus.distributed.DistributedConsensus` (messages
between processes) and the linear study's batched team only move the vectors and pick the weights.

``C_t`` must be doubly stochastic and put weight only on the graph's edges (Assumption 4.3 of Zhang et al., ICML
2018). With ``edge_drop_prob > 0`` each round drops every edge independently and rebuilds the weights on the
surviving edges, so ``C_t`` is i.i.d. over time and stays doubly stochastic; the network average is then still
preserved every round and reached in the limit.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterator, Sequence

import networkx as nx
import numpy as np
import torch as th

from sb3_deco.common.consensus.communicators import Communicator, InProcessCommunicator

WEIGHT_RULES = ("metropolis", "laplacian")
AGGREGATIONS = ("mean", "wmsr")


def wmsr_aggregate(own: th.Tensor, received: th.Tensor, trim: int) -> th.Tensor:
    """
    One W-MSR step, coordinate by coordinate (LeBlanc, Zhang, Koutsoukos and Sundaram, "Resilient asymptotic
    consensus in robust networks", IEEE JSAC 2013): of the neighbours' values, drop the ``trim`` largest among
    those above the agent's own value (all of them if fewer) and the ``trim`` smallest among those below it, then
    average the rest with the own value, equal weights.

    If at most ``trim`` neighbours of every honest agent are faulty and the graph is ``(2 trim + 1)``-robust (e.g. a
    complete graph on ``4 trim + 1`` or more agents: ``K_n`` is ``ceil(n / 2)``-robust), the honest agents' values
    stay within the range of their initial values and reach agreement, whatever the faulty agents send. Non-finite
    values count as extremes: ``+inf`` and NaN (which compares neither above nor below) rank above every number and
    ``-inf`` below, so they are the first trimmed, and the result stays finite while at most ``trim`` neighbours
    send them. Unlike the weighted mean, the rule does not preserve the network average.

    :param own: ``(p,)`` the agent's vector
    :param received: ``(d, p)`` its neighbours' vectors
    :param trim: ``F``, the number of extreme values dropped on each side
    :return: ``(p,)`` the new vector
    """
    if received.shape[0] == 0:
        return own.clone()
    d = received.shape[0]
    ranked = th.where(th.isnan(received), th.full_like(received, math.inf), received)
    ordered = th.sort(ranked, dim=0).values
    above = th.clamp((ranked > own).sum(dim=0), max=trim)
    below = th.clamp((ranked < own).sum(dim=0), max=trim)
    position = th.arange(d, device=own.device)[:, None]
    keep = (position >= below[None]) & (position < (d - above)[None])
    # Select, never multiply by the mask: a trimmed inf times 0 would be NaN.
    total = own + th.where(keep, ordered, th.zeros_like(ordered)).sum(dim=0)
    return total / (1 + keep.sum(dim=0))


def aggregate(
    own: th.Tensor,
    received: Sequence[th.Tensor],
    weights: Sequence[float] | np.ndarray,
    own_weight: float,
    aggregation: str = "mean",
    trim: int = 1,
) -> th.Tensor:
    """
    One agent's step of a mixing round, from its own vector and those its neighbours sent it this round.

    ``"mean"`` is ``c(i, i) x^i + Σ_k c(i, j_k) x^{j_k}``, summed in that order (own term first, then the
    neighbours as given); ``"wmsr"`` is :func:`wmsr_aggregate` and ignores the weights.

    :param own: ``(p,)`` the agent's vector
    :param received: its neighbours' ``(p,)`` vectors (only those that arrived: a lost neighbour is left out and its
        weight belongs in ``own_weight``)
    :param weights: ``c(i, j_k)``, one per received vector
    :param own_weight: ``c(i, i)``
    :param aggregation: one of :data:`AGGREGATIONS`
    :param trim: ``F`` of ``"wmsr"``
    :return: ``(p,)`` the agent's new vector
    :raises ValueError: for an aggregation not in :data:`AGGREGATIONS`
    """
    if aggregation == "wmsr":
        stacked = th.stack(list(received)) if received else own.new_zeros((0, own.numel()))
        return wmsr_aggregate(own, stacked, trim)
    if aggregation != "mean":
        raise ValueError(f"unknown aggregation {aggregation!r}; choose one of {AGGREGATIONS}")
    acc = own * float(own_weight)
    for weight, vector in zip(weights, received, strict=True):
        acc = acc + float(weight) * vector
    return acc


def senders(weights: np.ndarray) -> list[np.ndarray]:
    """
    :param weights: a round's ``(N, N)`` matrix ``C_t``
    :return: each agent's neighbours this round, the ``j ≠ i`` with ``c(i, j) > 0``, in increasing order
    """
    off_diagonal = (weights > 0.0) & ~np.eye(len(weights), dtype=bool)
    return [np.flatnonzero(row) for row in off_diagonal]


def mix_stacked(vectors: th.Tensor, weights: np.ndarray, aggregation: str = "mean", trim: int = 1) -> th.Tensor:
    """
    One mixing round of agents whose vectors are the rows of one tensor, all at hand (no messages).

    The mean is the product ``C_t X``: the same weighted sums as :func:`aggregate`'s, in one call instead of one
    per agent and edge (what the batched linear team needs over 100k iterations), with the sums rounded in the
    product's order, so the last bit may differ from :func:`aggregate`'s. Any other rule is :func:`aggregate`,
    agent by agent, over the neighbours of :func:`senders`.

    :param vectors: ``(N, p)`` one row per agent
    :param weights: the round's ``(N, N)`` matrix ``C_t``
    :param aggregation: one of :data:`AGGREGATIONS`
    :param trim: ``F`` of ``"wmsr"``
    :return: ``(N, p)`` the mixed rows
    """
    if aggregation == "mean":
        return th.as_tensor(weights, dtype=vectors.dtype) @ vectors
    rows = [
        aggregate(vectors[i], [vectors[j] for j in js], weights[i, js], weights[i, i], aggregation, trim)
        for i, js in enumerate(senders(weights))
    ]
    return th.stack(rows)


class RoundSchedule:
    """
    The order of a rollout's local fits and mixing rounds, the same for a team and the batched linear team: the
    local estimator fit runs in ``fit_blocks`` blocks, each followed by one round (decentralised gradient descent);
    the remaining ``rounds - fit_blocks`` rounds only mix. ``rounds=0`` is one fit and no mixing (an ablation).

    :param rounds: mixing rounds (``0`` where the algorithm does not mix)
    :param fit_blocks: blocks of the local fit (``1`` without mixing)
    """

    def __init__(self, rounds: int, fit_blocks: int = 1) -> None:
        self.rounds = int(rounds)
        # Without mixing there is nothing to interleave the local fit with.
        self.fit_blocks = int(fit_blocks) if self.rounds > 0 else 1

    def __iter__(self) -> Iterator[tuple[int, bool, bool]]:
        """:return: per step ``(r, fits, mixes)``: ``fits`` runs fit block ``r``, then ``mixes`` runs a round"""
        for r in range(max(self.rounds, 1)):
            yield r, r < self.fit_blocks, self.rounds > 0


def _adjacency(graph: nx.Graph, n: int) -> np.ndarray:
    adj = np.zeros((n, n), dtype=bool)
    for u, v in graph.edges():
        if u != v:
            adj[u, v] = adj[v, u] = True
    return adj


def metropolis_weights(adjacency: np.ndarray) -> np.ndarray:
    """
    Metropolis–Hastings weights ``c(i, j) = 1 / (1 + max(d_i, d_j))`` on edges, the rest on the diagonal.

    :param adjacency: symmetric boolean adjacency matrix without self-loops
    :return: a symmetric doubly stochastic matrix
    """
    deg = adjacency.sum(axis=1)
    weights = np.where(adjacency, 1.0 / (1.0 + np.maximum(deg[:, None], deg[None, :])), 0.0)
    np.fill_diagonal(weights, 1.0 - weights.sum(axis=1))
    return weights


def laplacian_weights(adjacency: np.ndarray) -> np.ndarray:
    """
    Laplacian weights ``I − L / (d_1 + d_2)``, with ``d_1, d_2`` the two largest degrees.

    :param adjacency: symmetric boolean adjacency matrix without self-loops
    :return: a symmetric doubly stochastic matrix
    """
    n = adjacency.shape[0]
    deg = adjacency.sum(axis=1).astype(float)
    top = np.sort(deg)[::-1]
    scale = top[0] + (top[1] if n > 1 else 0.0)
    if scale == 0.0:
        return np.eye(n)
    laplacian = np.diag(deg) - adjacency.astype(float)
    return np.eye(n) - laplacian / scale


def validate_weights(weights: np.ndarray, adjacency: np.ndarray, atol: float = 1e-8) -> None:
    """
    Check that ``weights`` is a valid consensus matrix for the graph.

    :param weights: candidate ``(N, N)`` matrix
    :param adjacency: boolean adjacency of the graph
    :param atol: tolerance on the row and column sums
    :raises ValueError: if it is not square, has negative entries, is not doubly stochastic, or puts
        weight off the graph's edges
    """
    n = adjacency.shape[0]
    if weights.shape != (n, n):
        raise ValueError(f"consensus weight matrix must have shape ({n}, {n}), got {weights.shape}")
    if not np.all(np.isfinite(weights)) or np.any(weights < -atol):
        raise ValueError("consensus weight matrix must be finite and non-negative")
    if not (np.allclose(weights.sum(axis=0), 1.0, atol=atol) and np.allclose(weights.sum(axis=1), 1.0, atol=atol)):
        raise ValueError("consensus weight matrix must be doubly stochastic (rows and columns sum to 1)")
    off_graph = ~adjacency & ~np.eye(n, dtype=bool)
    if np.any(np.abs(weights[off_graph]) > atol):
        i, j = np.argwhere(off_graph & (np.abs(weights) > atol))[0]
        raise ValueError(f"consensus weight matrix puts weight on ({i}, {j}), which is not an edge of the graph")


class ConsensusManager:
    """
    Mixes the agents' parameter vectors with their graph neighbours.

    :param graph: the communication graph; nodes are the agent names, or ``0..N-1`` in ``agents`` order
    :param agents: the agent names, in ``env.possible_agents`` order
    :param weights: ``"metropolis"`` (default), ``"laplacian"``, or a user ``(N, N)`` doubly stochastic
        matrix that is zero off the graph's edges
    :param rounds: mixing rounds per rollout (and per call to :meth:`mix`); ``0`` switches mixing off in a
        :class:`~sb3_deco.common.team.team.DecoTeam`, an ablation in which each estimator fits only its own reward
    :param fit_blocks: in a team, the local estimator fit is split into this many blocks, each followed by one
        of the first ``fit_blocks`` rounds (decentralised gradient descent); the remaining rounds only mix, which
        brings every agent to the network average of the fitted parameters (:class:`RoundSchedule`). ``1``
        (default) is the paper's order: fit, then mix
    :param edge_drop_prob: probability that each edge is down in a round (time-varying ``C_t``)
    :param seed: seed of the edge-drop random stream
    :param allow_disconnected: accept a disconnected graph (consensus then only holds per component)
    :param communicator: how vectors move between agents; in-process by default
    :param aggregation: ``"mean"`` (``Σ_j c(i, j) x^j``, the paper's step) or ``"wmsr"``, a resilient rule for
        neighbours that may be faulty or adversarial (:func:`wmsr_aggregate`; it does not preserve the network
        average, so use it only where faults are expected)
    :param trim: ``F`` of ``"wmsr"``, the number of extreme neighbour values dropped on each side
    """

    def __init__(
        self,
        graph: nx.Graph,
        agents: Sequence[str],
        weights: str | np.ndarray = "metropolis",
        rounds: int = 1,
        fit_blocks: int = 1,
        edge_drop_prob: float = 0.0,
        seed: int | None = None,
        allow_disconnected: bool = False,
        communicator: Communicator | None = None,
        aggregation: str = "mean",
        trim: int = 1,
    ) -> None:
        self.agents = list(agents)
        n = len(self.agents)
        self.graph = self._relabel(graph, self.agents)
        if n > 1 and not allow_disconnected and not nx.is_connected(self.graph):
            raise ValueError(
                "communication graph is disconnected, so consensus cannot reach the network average; to accept it, "
                "pass consensus={'allow_disconnected': True} to DecoTeam or DistributedDecoTeam "
                "(ConsensusManager(..., allow_disconnected=True) when you build the manager yourself)"
            )
        if int(rounds) < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        if not 0.0 <= edge_drop_prob < 1.0:
            raise ValueError(f"edge_drop_prob must be in [0, 1), got {edge_drop_prob}")
        if int(rounds) > 0 and not 1 <= int(fit_blocks) <= int(rounds):
            raise ValueError(f"fit_blocks must be between 1 and rounds ({rounds}), got {fit_blocks}")
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {aggregation!r}; choose one of {AGGREGATIONS}")
        if int(trim) < 0:
            raise ValueError(f"trim must be >= 0, got {trim}")
        self.aggregation, self.trim = aggregation, int(trim)
        self.rounds = int(rounds)
        self.fit_blocks = RoundSchedule(self.rounds, fit_blocks).fit_blocks
        self.edge_drop_prob = float(edge_drop_prob)
        self.seed = seed
        self.allow_disconnected = allow_disconnected
        self.adjacency = _adjacency(self.graph, n)
        self.weight_rule: str | None
        if isinstance(weights, str):
            if weights not in WEIGHT_RULES:
                raise ValueError(f"unknown consensus weights {weights!r}; choose one of {WEIGHT_RULES} or a matrix")
            self.weight_rule = weights
            self.base_weights = self._rule_weights(self.adjacency)
        else:
            matrix = np.asarray(weights, dtype=float)
            validate_weights(matrix, self.adjacency)
            if edge_drop_prob > 0 and not np.allclose(matrix, matrix.T):
                raise ValueError("edge_drop_prob needs a symmetric weight matrix to stay doubly stochastic")
            self.weight_rule = None
            self.base_weights = matrix
        self.communicator = communicator or InProcessCommunicator()
        self._rng = np.random.default_rng(seed)
        #: Number of mixing rounds run so far.
        self.num_rounds = 0

    @staticmethod
    def _relabel(graph: nx.Graph, agents: list[str]) -> nx.Graph:
        nodes = set(graph.nodes())
        if nodes == set(agents):
            mapping: dict[Hashable, int] = {a: i for i, a in enumerate(agents)}
        elif nodes == set(range(len(agents))):
            mapping = {i: i for i in range(len(agents))}
        else:
            raise ValueError(
                f"graph nodes {sorted(map(str, nodes))} do not match the agents {agents}; "
                f"use the agent names or 0..{len(agents) - 1} in possible_agents order"
            )
        relabelled = nx.Graph()
        relabelled.add_nodes_from(range(len(agents)))
        relabelled.add_edges_from((mapping[u], mapping[v]) for u, v in graph.edges() if u != v)
        return relabelled

    def _rule_weights(self, adjacency: np.ndarray) -> np.ndarray:
        if self.weight_rule == "laplacian":
            return laplacian_weights(adjacency)
        return metropolis_weights(adjacency)

    def live_edges(self) -> np.ndarray:
        """
        Draw which edges are up in the next round (all of them without ``edge_drop_prob``). Every process that
        builds the manager with the same seed draws the same edges, round after round.

        :return: ``(N, N)`` symmetric boolean adjacency of the edges that are up
        """
        if self.edge_drop_prob == 0.0:
            return self.adjacency.copy()
        upper = np.triu(self.adjacency, 1) & (self._rng.random(self.adjacency.shape) >= self.edge_drop_prob)
        return upper | upper.T

    def weight_matrix(self) -> np.ndarray:
        """
        Draw the matrix ``C_t`` for the next round.

        :return: the fixed matrix, or with ``edge_drop_prob > 0`` one rebuilt on the surviving edges
        """
        if self.edge_drop_prob == 0.0:
            return self.base_weights
        alive = self.live_edges()
        if self.weight_rule is not None:
            return self._rule_weights(alive)
        # A dropped edge's weight returns to both endpoints' diagonals, which keeps a symmetric matrix
        # doubly stochastic.
        weights = np.where(alive, self.base_weights, 0.0)
        np.fill_diagonal(weights, 0.0)
        np.fill_diagonal(weights, 1.0 - weights.sum(axis=1))
        return weights

    def mix_once(self, vectors: list[th.Tensor], weights: np.ndarray) -> list[th.Tensor]:
        """
        One round of :func:`aggregate` for every agent, with every off-diagonal term sent over an edge.

        :param vectors: one 1-D tensor per agent, in agent order
        :param weights: the round's matrix ``C_t``
        :return: the mixed vectors
        """
        senders_to = senders(weights)  # j with c(i, j) > 0: i receives from j
        for j, receivers in enumerate(senders(weights.T)):  # i with c(i, j) > 0: j sends to i
            for i in receivers:
                self.communicator.send(j, int(i), vectors[j])
        mixed = [
            aggregate(
                vectors[i],
                [self.communicator.recv(i, int(j)) for j in senders_to[i]],
                weights[i, senders_to[i]],
                weights[i, i],
                self.aggregation,
                self.trim,
            )
            for i in range(len(vectors))
        ]
        self.num_rounds += 1
        return mixed

    def mix(self, vectors: dict[str, th.Tensor], rounds: int | None = None) -> dict[str, th.Tensor]:
        """
        Run ``rounds`` mixing rounds on one parameter vector per agent.

        :param vectors: agent name -> 1-D tensor; all of the same size
        :param rounds: override of the manager's ``rounds``
        :return: agent name -> mixed 1-D tensor
        """
        if set(vectors) != set(self.agents):
            raise ValueError(f"mix() needs one vector for each agent {self.agents}, got {sorted(vectors)}")
        current = [vectors[a].detach() for a in self.agents]
        if len({v.shape for v in current}) != 1:
            raise ValueError("all agents' consensus vectors must have the same shape")
        for _ in range(self.rounds if rounds is None else int(rounds)):
            current = self.mix_once(current, self.weight_matrix())
        return dict(zip(self.agents, current, strict=True))

    @staticmethod
    def disagreement(vectors: dict[str, th.Tensor]) -> float:
        """
        :param vectors: agent name -> 1-D tensor
        :return: ``max_i ‖x^i − mean_j x^j‖``, the distance from consensus
        """
        stacked = th.stack([v.detach().double() for v in vectors.values()])
        return float((stacked - stacked.mean(dim=0)).norm(dim=1).max())

    def config(self) -> dict:
        """:return: the settings as plain JSON-serialisable data (for ``team.json``)"""
        return {
            "weights": self.weight_rule if self.weight_rule is not None else self.base_weights.tolist(),
            "rounds": self.rounds,
            "fit_blocks": self.fit_blocks,
            "edge_drop_prob": self.edge_drop_prob,
            "seed": self.seed,
            "allow_disconnected": self.allow_disconnected,
            "aggregation": self.aggregation,
            "trim": self.trim,
        }

    def rng_state(self) -> dict:
        """:return: the state of the generator that draws the dropped edges (JSON data, for checkpoints)"""
        return dict(self._rng.bit_generator.state)

    def set_rng_state(self, state: dict) -> None:
        """Continue the edge-drop draws from a state returned by :meth:`rng_state`."""
        self._rng.bit_generator.state = state

    def edges(self) -> list[tuple[str, str]]:
        """:return: the graph's edges as agent-name pairs"""
        return [(self.agents[u], self.agents[v]) for u, v in self.graph.edges()]
