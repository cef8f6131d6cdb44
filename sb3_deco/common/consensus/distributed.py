"""Consensus between processes on ``torch.distributed``: messages cross graph edges only.

Each rank owns some agents (agent ``i`` on rank ``i % world_size`` by default). A mixing round is one batch of
point-to-point messages (``isend``/``irecv`` over gloo, also when the learners train on a GPU: the messages are
small CPU vectors, which nccl cannot carry, so a job that uses nccl passes a gloo ``group``): every
agent sends its vector to each neighbour whose edge is up this round, to the neighbour's rank, in a fixed order
(sorted by sender, then receiver; the tag encodes the pair). Vectors of agents on the same rank never leave it.
What crosses the network per round is one vector (plus one float) per live edge and direction: parameters only,
never rewards.

Weights are Metropolis weights, ``c(i, j) = 1 / (1 + max(d_i, d_j))``, built from the degrees in the messages:
each message carries its sender's live degree this round, so both ends of an edge compute the same weight and the
matrix stays symmetric and doubly stochastic on the live graph, with no global view. Time-varying ``C_t``
(``edge_drop_prob``) is drawn on every rank from the shared seed, identically.

**Faults.** A rank counts as failed when its process is gone (its connection closes: found at once) or when its
heartbeat stops for ``timeout`` seconds (a lost machine, a frozen process). A thread per peer trades a one-float
heartbeat with that peer every ``timeout / 5`` seconds (1 s at most), on the same process group: a rank that is
busy (a long update, a save, a slow machine) beats from its thread and is waited for, however long its next
message takes, up to the process group's own timeout (``init_process_group(timeout=...)``), which bounds a hang.
``on_peer_failure="raise"`` stops with :class:`PeerFailureError` naming the rank and its agents. ``"drop"``
removes that rank's agents from the graph: the survivors put the weight of the lost edges on their own vector this
round (so the matrix on the live agents stays doubly stochastic) and leave them out from then on; the event is
logged, and if the live graph splits, each component goes on alone (also logged). A rank that itself did not run
for more than ``timeout / 2`` (a stopped process, a paused machine) may have been dropped by its peers: at its next
failed message it stops with :class:`PeerFailureError` instead of going on alone. :meth:`DistributedConsensus.agree`
makes the live ranks agree on the failed ones (a team calls it before saving). :meth:`DistributedConsensus.close`
stops the heartbeats (before ``destroy_process_group``).
"""

from __future__ import annotations

import datetime
import itertools
import logging
import threading
import time
import weakref
from collections.abc import Sequence
from typing import Any

import networkx as nx
import numpy as np
import torch as th
import torch.distributed as dist

from sb3_deco.common.consensus.manager import AGGREGATIONS, ConsensusManager, aggregate

logger = logging.getLogger(__name__)
FAILURE_MODES = ("raise", "drop")
#: Rounds of :meth:`DistributedConsensus.agree`: the second covers a rank that fails during the first.
AGREEMENT_ROUNDS = 2
# Each DistributedConsensus beats under its own tag, far above the message tags, so that two built in one process
# (every rank builds them in the same order) never take each other's beats.
_HEARTBEAT_TAGS = itertools.count(1 << 30)


def _clock() -> float:
    # Linux's boot-time clock also runs while the machine is suspended, when a frozen rank's peers drop it.
    return time.clock_gettime(time.CLOCK_BOOTTIME) if hasattr(time, "CLOCK_BOOTTIME") else time.monotonic()


class PeerFailureError(RuntimeError):
    """A neighbouring rank died or did not answer within the timeout (``on_peer_failure="raise"``)."""


def exchange(
    sends: dict[int, th.Tensor],
    receives: dict[int, th.Tensor],
    tag: int,
    timeout: datetime.timedelta | None,
    group: dist.ProcessGroup | None = None,
) -> set[int]:
    """
    Post every send, then every receive (each in rank order), and wait for each.

    :param sends: peer rank -> tensor to send it
    :param receives: peer rank -> buffer to receive its tensor into
    :param tag: the message tag (both ends use the same)
    :param timeout: how long each wait may take; None: the process group's timeout. A wait that times out closes
        the connection to that peer for good (gloo does), so only a heartbeat waits with a short one
    :param group: the process group
    :return: the peers that failed: the connection closed, or no answer in time
    """
    failed: set[int] = set()
    works: list[tuple[int, Any]] = []
    for op, tensors in ((dist.isend, sends), (dist.irecv, receives)):
        for peer, tensor in sorted(tensors.items()):
            if peer in failed:
                continue
            try:
                works.append((peer, op(tensor, peer, group=group, tag=tag)))
            except RuntimeError:  # the connection to a dead rank is already known to be gone
                failed.add(peer)
    for peer, work in works:
        if peer in failed:
            continue
        try:
            work.wait() if timeout is None else work.wait(timeout)
        except RuntimeError:
            failed.add(peer)
    return failed


class Heartbeat:
    """
    Tells a slow rank from a dead one. One thread per peer trades a one-float message with that peer every
    ``interval`` seconds, on the training messages' process group under its own tag. A peer whose beat does not come
    within ``timeout`` is lost; the wait that timed out closes gloo's connection to it, which also ends this
    process's other waits on that peer. A busy rank keeps beating from its threads. A clock thread notes when this
    process itself did not run for more than ``timeout / 2``.

    :param peers: the other ranks
    :param tag: the heartbeat's message tag
    :param timeout: seconds without a beat before a peer is lost
    :param group: the process group
    """

    def __init__(self, peers: Sequence[int], tag: int, timeout: float, group: dist.ProcessGroup | None = None):
        self.tag, self.group = tag, group
        self.timeout = datetime.timedelta(seconds=float(timeout))
        self.interval = min(1.0, float(timeout) / 5)
        self._freeze_limit = self.interval + float(timeout) / 2
        #: Peers whose beat stopped or whose connection closed.
        self.lost: set[int] = set()
        #: Peers that said goodbye (:meth:`close` on their side).
        self.left: set[int] = set()
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the peers' threads write `lost` and `left` while the main thread reads them
        self._tick = _clock()
        self._frozen_at = -float("inf")
        self._threads = [threading.Thread(target=self._beat, args=(p,), daemon=True) for p in peers]
        self._threads.append(threading.Thread(target=self._watch_clock, daemon=True))
        for thread in self._threads:
            thread.start()

    def _beat(self, peer: int) -> None:
        first = True
        while True:
            leaving = self._stop.is_set()
            inbox = th.full((1,), -1.0, dtype=th.float64)
            beat = th.full((1,), 0.0 if leaving else 1.0, dtype=th.float64)  # 0: goodbye
            try:
                # The first beat waits as any message does: the peer may still be building its team.
                failed = exchange({peer: beat}, {peer: inbox}, self.tag, None if first else self.timeout, self.group)
            except ValueError:  # the process group was destroyed without close(): nothing left to beat on
                return
            first = False
            if failed or leaving or float(inbox) == 0.0:
                if not leaving:
                    with self._lock:
                        (self.lost if failed else self.left).add(peer)
                return
            self._stop.wait(self.interval)

    def _watch_clock(self) -> None:
        while not self._stop.wait(self.interval):
            now = _clock()
            if now - self._tick > self._freeze_limit:
                self._frozen_at = now
            self._tick = now

    def gone(self) -> set[int]:
        """:return: the peers lost or gone (no message to them can arrive)"""
        with self._lock:
            return self.lost | self.left

    def froze_since(self, since: float) -> bool:
        """
        :param since: a time of :func:`_clock`
        :return: whether this process stopped running for more than ``timeout / 2`` since then (its peers may have
            counted it as failed)
        """
        stalled = not self._stop.is_set() and _clock() - self._tick > self._freeze_limit
        return self._frozen_at >= since or stalled

    def close(self) -> None:
        """Say goodbye to every peer still beating and stop the threads."""
        self._stop.set()
        for thread in self._threads:
            thread.join(self.timeout.total_seconds() + self.interval)


class DistributedConsensus:
    """
    The consensus step of a team whose agents live in several processes.

    :param graph: the communication graph (agent names or ``0..N-1``), the same on every rank
    :param agents: all agents' names, in ``possible_agents`` order
    :param owners: agent index -> the rank that holds it (default ``i % world_size``)
    :param rounds: mixing rounds per :meth:`mix`
    :param fit_blocks: as for :class:`~sb3_deco.common.consensus.manager.ConsensusManager` (used by a team)
    :param edge_drop_prob: probability that an edge is down in a round (drawn from ``seed`` on every rank alike)
    :param seed: seed of the edge-drop draws; must be equal on all ranks
    :param aggregation: ``"mean"`` (Metropolis weights) or ``"wmsr"`` (resilient, see
        :func:`~sb3_deco.common.consensus.manager.wmsr_aggregate`); either is applied by
        :func:`~sb3_deco.common.consensus.manager.aggregate`, as in one process
    :param trim: ``F`` of ``"wmsr"``
    :param timeout: seconds without a heartbeat before a peer's rank counts as failed (a rank that is only slow
        keeps beating and is waited for; see the module doc)
    :param on_peer_failure: ``"raise"`` or ``"drop"`` (see the module doc)
    :param group: the process group (the default group when None); every rank of it builds this object
    :param allow_disconnected: accept a disconnected graph, as for the in-process manager
    """

    def __init__(
        self,
        graph: nx.Graph,
        agents: Sequence[str],
        owners: Sequence[int] | None = None,
        rounds: int = 1,
        fit_blocks: int = 1,
        edge_drop_prob: float = 0.0,
        seed: int | None = None,
        aggregation: str = "mean",
        trim: int = 1,
        timeout: float = 30.0,
        on_peer_failure: str = "raise",
        group: dist.ProcessGroup | None = None,
        allow_disconnected: bool = False,
    ):
        if on_peer_failure not in FAILURE_MODES:
            raise ValueError(f"on_peer_failure must be one of {FAILURE_MODES}, got {on_peer_failure!r}")
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {aggregation!r}; choose one of {AGGREGATIONS}")
        if not dist.is_initialized():
            raise RuntimeError("torch.distributed is not initialised: call init_process_group first (or use torchrun)")
        if dist.get_backend(group) == "nccl":
            raise ValueError(
                "the messages are small CPU vectors, which nccl cannot carry: pass a gloo group, e.g. "
                "group=torch.distributed.new_group(backend='gloo') beside the nccl one (the learners may stay on GPU)"
            )
        # The in-process manager checks the graph and draws the live edges, identically on every rank.
        self.manager = ConsensusManager(
            graph,
            agents,
            rounds=rounds,
            fit_blocks=fit_blocks,
            edge_drop_prob=edge_drop_prob,
            seed=seed,
            allow_disconnected=allow_disconnected,
            aggregation=aggregation,
            trim=trim,
        )
        self.agents = list(agents)
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = world = dist.get_world_size(group)
        self.owners = list(owners) if owners is not None else [i % world for i in range(len(self.agents))]
        if len(self.owners) != len(self.agents) or not all(0 <= r < world for r in self.owners):
            raise ValueError(f"owners must give a rank in 0..{world - 1} for each of the {len(self.agents)} agents")
        self.local = [i for i, r in enumerate(self.owners) if r == self.rank]
        self.rounds, self.aggregation, self.trim = int(rounds), aggregation, int(trim)
        self.fit_blocks = self.manager.fit_blocks
        self.timeout = datetime.timedelta(seconds=float(timeout))
        self.on_peer_failure = on_peer_failure
        #: Agents whose rank failed (``"drop"``); they are out of the graph from then on.
        self.dead: set[int] = set()
        #: What happened, for logs and tests: (round, message).
        self.events: list[tuple[int, str]] = []
        self.num_rounds = 0
        self._components = 1
        # Tags: consensus messages below n², then the agreement rounds; a team's own messages use `free_tag`.
        n = len(self.agents)
        self._agree_tag = n * n
        self.free_tag = self._agree_tag + AGREEMENT_ROUNDS
        self._last_contact = _clock()
        peers = [r for r in range(world) if r != self.rank]
        self.heartbeat = Heartbeat(peers, next(_HEARTBEAT_TAGS), timeout, group)
        # Also at interpreter exit: a heartbeat thread still inside gloo then would abort the process.
        weakref.finalize(self, self.heartbeat.close)

    # What a saved team records, as the in-process manager gives it (DecoTeam.load rebuilds that manager).
    def config(self) -> dict:
        """:return: the settings, as :meth:`ConsensusManager.config` gives them"""
        return self.manager.config()

    def rng_state(self) -> dict:
        """:return: the state of the edge-drop draws (equal on every rank)"""
        return self.manager.rng_state()

    def set_rng_state(self, state: dict) -> None:
        """Continue the edge-drop draws from :meth:`rng_state`."""
        self.manager.set_rng_state(state)

    def edges(self) -> list[tuple[str, str]]:
        """:return: the graph's edges as agent-name pairs"""
        return self.manager.edges()

    @property
    def dead_ranks(self) -> set[int]:
        """:return: the ranks dropped after a failure (``"drop"``)"""
        return {self.owners[i] for i in self.dead}

    def _tag(self, src: int, dst: int) -> int:
        return src * len(self.agents) + dst

    def mix(self, vectors: dict[str, th.Tensor], rounds: int | None = None) -> dict[str, th.Tensor]:
        """
        :param vectors: this rank's agents -> 1-D tensor (all agents' vectors have the same size)
        :param rounds: override of ``rounds``
        :return: this rank's agents -> mixed vector
        """
        expected = {self.agents[i] for i in self.local}
        if set(vectors) != expected:
            raise ValueError(f"rank {self.rank} holds agents {sorted(expected)}, got vectors for {sorted(vectors)}")
        current = {i: vectors[self.agents[i]].detach().double() for i in self.local}
        for _ in range(self.rounds if rounds is None else int(rounds)):
            current = self._round(current)
        return {self.agents[i]: current[i].to(vectors[self.agents[i]].dtype) for i in self.local}

    def _round(self, current: dict[int, th.Tensor]) -> dict[int, th.Tensor]:
        live = self.manager.live_edges()  # drawn on every rank, so the streams stay in step
        for k in self.dead:
            live[k, :] = live[:, k] = False
        degree = live.sum(axis=1)
        # Every message: [vector, sender's live degree]; receive buffers likewise.
        size = next(iter(current.values())).numel() + 1
        outgoing: dict[tuple[int, int], th.Tensor] = {}
        incoming: dict[tuple[int, int], th.Tensor] = {}
        works: list[tuple[int, dist.Work | None]] = []
        pairs = sorted((i, int(j)) for i in self.local for j in np.flatnonzero(live[i]))
        for i, j in pairs:
            outgoing[(i, j)] = th.cat([current[i], th.tensor([float(degree[i])], dtype=th.float64)])
        failed_ranks = {self.owners[j] for _, j in pairs} & self.heartbeat.gone()
        for i, j in pairs:  # sends first, then receives, each in (sender, receiver) order
            if self.owners[j] != self.rank:
                works.append((self.owners[j], self._start(dist.isend, outgoing[(i, j)], i, j, failed_ranks)))
        for i, j in pairs:
            if self.owners[j] == self.rank:
                incoming[(j, i)] = outgoing[(j, i)]  # j is local too, so (j, i) is one of this rank's pairs
            else:
                buffer = th.zeros(size, dtype=th.float64)
                incoming[(j, i)] = buffer
                works.append((self.owners[j], self._start(dist.irecv, buffer, j, i, failed_ranks)))
        for peer, work in works:
            if work is None or peer in failed_ranks:
                continue
            try:
                work.wait()  # a dead peer's connection closes, and the heartbeat closes a silent one's
            except RuntimeError:
                failed_ranks.add(peer)
        self._after(failed_ranks)
        mixed = {}
        for i in self.local:
            neighbours = [int(j) for j in np.flatnonzero(live[i]) if self.owners[j] not in failed_ranks]
            messages = [incoming[(j, i)] for j in neighbours]
            # Metropolis weights from both ends' degrees as sent; a lost edge's weight stays on the diagonal.
            weights = [1.0 / (1.0 + max(float(degree[i]), float(m[-1]))) for m in messages]
            received = [m[:-1] for m in messages]
            mixed[i] = aggregate(current[i], received, weights, 1.0 - sum(weights), self.aggregation, self.trim)
        self.num_rounds += 1
        return mixed

    def _start(self, op, tensor: th.Tensor, src: int, dst: int, failed: set[int]) -> dist.Work | None:  # type: ignore[no-untyped-def]
        peer = self.owners[dst if op is dist.isend else src]
        if peer in failed:
            return None
        try:
            return op(tensor, peer, group=self.group, tag=self._tag(src, dst))
        except RuntimeError:  # the connection to a dead rank is already known to be gone
            failed.add(peer)
            return None

    def exchange(self, sends: dict[int, th.Tensor], receives: dict[int, th.Tensor], tag: int) -> set[int]:
        """
        :func:`exchange` with failure handling: what a team's other messages (actions, saving) go through.

        :param sends: peer rank -> tensor to send it
        :param receives: peer rank -> buffer to receive its tensor into
        :param tag: the message tag, at least :attr:`free_tag`
        :return: the peers that failed (already handled: see :meth:`handle_failure`)
        """
        gone = (set(sends) | set(receives)) & self.heartbeat.gone()
        live_sends = {p: t for p, t in sends.items() if p not in gone}
        live_receives = {p: t for p, t in receives.items() if p not in gone}
        failed = gone | exchange(live_sends, live_receives, tag, None, self.group)
        self._after(failed)
        return failed

    def _after(self, failed: set[int]) -> None:
        if failed:
            self.handle_failure(failed)
        else:
            self._last_contact = _clock()

    def agree(self) -> set[int]:
        """
        Make the live ranks agree on which ranks failed (a team does before it saves): in each of
        :data:`AGREEMENT_ROUNDS` rounds, every live rank sends each other live rank the ranks it knows failed, and
        handles those it learns of (``"drop"`` drops them, ``"raise"`` raises). A rank that failed before is found
        by every live rank in the first round (each of them either knew or waits for its message); the second
        round spreads a failure during the first. Call it on every rank.

        :return: the failed ranks
        :raises PeerFailureError: with ``"raise"`` if a rank failed; or if the peers count this rank as failed
        """
        for r in range(AGREEMENT_ROUNDS):
            peers = [p for p in range(self.world_size) if p != self.rank and p not in self.dead_ranks]
            known = th.zeros(self.world_size, dtype=th.float64)
            known[sorted(self.dead_ranks)] = 1.0
            inboxes = {p: th.zeros(self.world_size, dtype=th.float64) for p in peers}
            failed = self.exchange(dict.fromkeys(peers, known), inboxes, self._agree_tag + r)
            told = {int(k) for p in peers if p not in failed for k in th.nonzero(inboxes[p]).flatten()}
            if self.rank in told:
                raise PeerFailureError(
                    f"rank {self.rank}: its peers count it as failed (it was silent for more than {self.timeout}); "
                    "it stops rather than go on alone"
                )
            new = told - self.dead_ranks
            if new:
                self.handle_failure(new)
        return self.dead_ranks

    def close(self) -> None:
        """Stop the heartbeats, saying goodbye to the peers (call it before ``destroy_process_group``)."""
        self.heartbeat.close()

    def handle_failure(self, ranks: set[int]) -> None:
        """
        React to ranks found dead (here, or by a team's other messages): raise, or drop their agents.

        :param ranks: the ranks that failed
        :raises PeerFailureError: with ``on_peer_failure="raise"``, naming the ranks and their agents; and in either
            mode if this process itself did not run for more than ``timeout / 2`` since its last good message (the
            peers may have dropped it, and going on alone would split the team)
        """
        lost = sorted(i for i, r in enumerate(self.owners) if r in ranks)
        names = [self.agents[i] for i in lost]
        message = f"rank(s) {sorted(ranks)} holding agent(s) {names} died or did not answer within {self.timeout}"
        if self.heartbeat.froze_since(self._last_contact):
            self.close()
            raise PeerFailureError(
                f"rank {self.rank}: this process did not run for more than half of timeout={self.timeout} (stopped "
                f"or paused), and then {message}: its peers may have dropped it, so it stops rather than go on alone"
            )
        if self.on_peer_failure == "raise":
            self.close()
            raise PeerFailureError(f"rank {self.rank}: {message} (on_peer_failure='raise')")
        self.dead.update(lost)
        self.events.append((self.num_rounds, f"dropped {names}: {message}"))
        logger.warning("rank %d: %s; their edges are dropped and training goes on", self.rank, message)
        live = nx.Graph()
        live.add_nodes_from(i for i in range(len(self.agents)) if i not in self.dead)
        live.add_edges_from((u, v) for u, v in self.manager.graph.edges() if u not in self.dead and v not in self.dead)
        components = nx.number_connected_components(live)
        if components > self._components:
            self._components = components
            note = f"the live graph split into {components} components: each goes on alone"
            self.events.append((self.num_rounds, note))
            logger.warning("rank %d: %s", self.rank, note)
