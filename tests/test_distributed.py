"""Consensus across processes on torch.distributed (gloo, loopback): equivalence and faults."""

import datetime
import multiprocessing
import os
import socket

import networkx as nx
import numpy as np
import pytest
import torch as th
import torch.distributed as dist
import torch.multiprocessing as mp

from sb3_deco import ConsensusManager

pytestmark = pytest.mark.distributed

AGENTS = [f"agent_{i}" for i in range(4)]
GRAPH = nx.Graph([(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_vectors(n_agents: int) -> dict[str, th.Tensor]:
    rng = np.random.default_rng(42)
    return {f"agent_{i}": th.tensor(rng.normal(size=6), dtype=th.float32) for i in range(n_agents)}


def poisoned(vectors: dict[str, th.Tensor], poison: dict[str, list[float]]) -> dict[str, th.Tensor]:
    """The vectors with those of the faulty agents in ``poison`` replaced (a faulty agent keeps sending garbage:
    W-MSR leaves its own non-finite value non-finite)."""
    return {a: th.tensor(poison[a], dtype=v.dtype) if a in poison else v for a, v in vectors.items()}


def worker(rank, world, port, out, job):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=20))
    from sb3_deco.common.consensus.distributed import DistributedConsensus, PeerFailureError

    n = job["n_agents"]
    agents = [f"agent_{i}" for i in range(n)]
    graph = GRAPH if n == 4 else nx.complete_graph(n)
    consensus = DistributedConsensus(
        graph,
        agents,
        edge_drop_prob=job.get("drop", 0.0),
        seed=5,
        timeout=5.0,
        on_peer_failure=job.get("mode", "raise"),
        aggregation=job.get("aggregation", "mean"),
    )
    start = poisoned(start_vectors(n), job.get("poison", {}))
    local = {a: v for a, v in start.items() if a in {agents[i] for i in consensus.local}}
    result: dict = {}
    if job.get("count_rule"):  # count the calls of the consensus module's rule
        from sb3_deco.common.consensus import distributed
        from sb3_deco.common.consensus import manager as rule

        result["same_rule"] = distributed.aggregate is rule.aggregate
        calls = result["rule_calls"] = []
        original = distributed.aggregate
        distributed.aggregate = lambda *args: calls.append(args[4]) or original(*args)
    try:
        if rank == job.get("dies", -1):
            consensus.mix(local, rounds=job["die_after"])
            os._exit(0)  # killed: no goodbye to the peers
        result["mixed"] = consensus.mix(local, rounds=job["rounds"])
        result["events"] = consensus.events
    except PeerFailureError as exc:
        result["error"] = str(exc)
    th.save(result, os.path.join(out, f"rank{rank}.pt"))
    os._exit(0)  # do not wait for dead peers in destroy_process_group


#: Ranks fork from a server that imported the libraries once per test session (seconds saved per start); the server
#: never ran torch code, so forking from it is safe. Where there is no forkserver, each rank starts afresh. torch.optim
#: imports torch._dynamo when the first optimiser is built: preloaded too.
START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
PRELOAD = [
    "torch.distributed",
    "torch._dynamo",
    "sb3_deco",
    "sb3_deco.common.team.distributed",
    "sb3_deco_envs.spread",
    "sb3_deco_envs.spread_vec",
]


def run(world, job, tmp_path, target=worker, wait=90):
    """Start ``world`` ranks of ``target``; join each alone (a dead rank must not stop the others, as
    ``ProcessContext.join`` would); return what each rank that finished saved."""
    if START_METHOD == "forkserver":
        multiprocessing.get_context("forkserver").set_forkserver_preload(PRELOAD)  # used when the server starts
    ctx = mp.start_processes(
        target, args=(world, free_port(), str(tmp_path), job), nprocs=world, join=False, start_method=START_METHOD
    )
    for p in ctx.processes:
        p.join(wait)
    return {r: th.load(tmp_path / f"rank{r}.pt") for r in range(world) if (tmp_path / f"rank{r}.pt").exists()}


@pytest.mark.parametrize("world", [2, 4])
def test_distributed_mixing_equals_the_in_process_manager(world, tmp_path):
    # Time-varying C_t (edge drops) drawn from the shared seed on every rank; agents spread over the ranks.
    results = run(world, {"n_agents": 4, "rounds": 7, "drop": 0.3}, tmp_path)
    assert sorted(results) == list(range(world))
    want = ConsensusManager(GRAPH, AGENTS, rounds=7, edge_drop_prob=0.3, seed=5).mix(start_vectors(4))
    got = {a: v for r in results.values() for a, v in r["mixed"].items()}
    assert sorted(got) == AGENTS
    for agent in AGENTS:
        np.testing.assert_allclose(got[agent].numpy(), want[agent].numpy(), atol=1e-6)


def test_distributed_wmsr_equals_the_in_process_rule(tmp_path):
    # The resilient rule across processes gives what it gives in one process (agents 0, 2 on rank 0; 1, 3 on 1).
    results = run(2, {"n_agents": 4, "rounds": 5, "aggregation": "wmsr"}, tmp_path)
    want = ConsensusManager(GRAPH, AGENTS, rounds=5, seed=5, aggregation="wmsr").mix(start_vectors(4))
    got = {a: v for r in results.values() for a, v in r["mixed"].items()}
    start = start_vectors(4)
    assert any(not th.allclose(got[a], start[a]) for a in AGENTS)  # the rule moved some vectors
    for agent in AGENTS:
        np.testing.assert_allclose(got[agent].numpy(), want[agent].numpy(), atol=1e-6)


def test_a_dead_rank_raises_a_clear_error_with_raise(tmp_path):
    results = run(3, {"n_agents": 3, "rounds": 5, "dies": 2, "die_after": 2, "mode": "raise"}, tmp_path)
    assert sorted(results) == [0, 1]
    for rank in (0, 1):
        assert "rank(s) [2] holding agent(s) ['agent_2'] died or did not answer" in results[rank]["error"]


def test_survivors_drop_a_dead_rank_and_reach_the_live_average(tmp_path):
    results = run(3, {"n_agents": 3, "rounds": 40, "dies": 2, "die_after": 2, "mode": "drop"}, tmp_path)
    assert sorted(results) == [0, 1]
    events = results[0]["events"]
    assert events and events[0][0] == 2 and "dropped ['agent_2']" in events[0][1]
    # From the failure round on, the survivors mix among themselves with doubly stochastic weights: they reach
    # the average of their vectors at that round.
    before = ConsensusManager(nx.complete_graph(3), [f"agent_{i}" for i in range(3)], rounds=2).mix(start_vectors(3))
    live_average = (before["agent_0"] + before["agent_1"]).double() / 2
    for rank, agent in ((0, "agent_0"), (1, "agent_1")):
        np.testing.assert_allclose(results[rank]["mixed"][agent].double().numpy(), live_average.numpy(), atol=1e-6)


def test_distributed_wmsr_trims_non_finite_values_from_a_faulty_agent(tmp_path):
    # K5 is 3-robust, so W-MSR with F = 1 tolerates agent_4 (on rank 0 with agents 0 and 2) sending inf, -inf and NaN.
    poison = {"agent_4": [np.inf, -np.inf, np.nan, np.inf, np.nan, -np.inf]}
    results = run(2, {"n_agents": 5, "rounds": 30, "aggregation": "wmsr", "poison": poison}, tmp_path)
    assert sorted(results) == [0, 1]
    got = {a: v for r in results.values() for a, v in r["mixed"].items()}
    agents = [f"agent_{i}" for i in range(5)]
    start = poisoned(start_vectors(5), poison)
    want = ConsensusManager(nx.complete_graph(5), agents, rounds=30, aggregation="wmsr").mix(start)
    honest = agents[:4]
    initial = np.stack([start[a].numpy() for a in honest])
    final = np.stack([got[a].numpy() for a in honest])
    assert np.isfinite(final).all()
    assert (final >= initial.min(axis=0) - 1e-6).all() and (final <= initial.max(axis=0) + 1e-6).all()
    for agent in honest:  # the same rule in both paths (float64 on the wire, float32 vectors: within 1e-6)
        np.testing.assert_allclose(got[agent].numpy(), want[agent].numpy(), atol=1e-6)


def test_distributed_mixing_calls_the_consensus_module_rule(tmp_path):
    results = run(2, {"n_agents": 4, "rounds": 3, "aggregation": "wmsr", "count_rule": True}, tmp_path)
    assert sorted(results) == [0, 1]
    for result in results.values():
        assert result["same_rule"] and result["rule_calls"] == ["wmsr"] * 2 * 3  # two agents per rank, three rounds
